"""The carrier study (benchmarks/carriers.py): fidelity, robustness and speed of every carrier. Its tables (its run is still in the benchmark script, not yet moved here)."""

from __future__ import annotations

def table(r: dict) -> str | None:

    def acc(v):
        return "-" if v is None else f"{100 * v:.1f}%"

    lines = ["| carrier | size | PSNR dB | SSIM | bits clean | JPEG q75 | resize 0.9 | ms / image |",
             "|---|---|---|---|---|---|---|---|"]
    for row in sorted(r["rows"], key=lambda x: (x["carrier"], x["size"])):
        lines.append(f"| {row['carrier']} | {row['size']} | {row['psnr_db']:.1f} | {row['ssim']:.3f} | "
                     f"{acc(row['bit_acc_clean'])} | {acc(row['bit_acc_jpeg75'])} | {acc(row['bit_acc_resize'])} | "
                     f"{row['ms_per_image']:.1f} |")
    lines.append("")
    lines.append(f"Secret `{r['secret']}` (6 bits), frames of both views along expert trajectories of "
                 f"{', '.join(r['tasks'])}; one CPU thread; "
                 + "; ".join(f"`{c.strip()}`" for c in r.get("commands", [r["command"]])) + ".")
    return "\n".join(lines)


def stegastamp_values(r: dict) -> dict[str, str]:
    """The numbers docs/carriers.md quotes from stegastamp_train.json: steps, minutes, held-out PSNR and bit
    accuracy (whole frames, after JPEG q75, the training crop), and whether the weights pass the rule to ship."""
    from guardvla.carriers.stegastamp.train import ships  # import cost: torch, only for these values

    def bits(key: str) -> str:
        return f"{100 * r[key]:.1f}%" if key in r else "(not measured)"

    return {"steps": str(r["steps"]), "minutes": f"{r['minutes']:.0f}", "psnr": f"{r['heldout_psnr_db']:.1f} dB",
            "bit_acc": bits("heldout_bit_acc"), "bit_acc_jpeg75": bits("heldout_bit_acc_jpeg75"),
            "bit_acc_crop": bits("heldout_bit_acc_crop"), "cpu": (r.get("machine") or {}).get("cpu", "-"),
            "shipped": "passes the rule for shipping weights (at least 99% bits at 35 dB), so they ship" if ships(r) else
            "is under the 99% bar for shipping weights, so none ship"}
