"""The frontier study on the causal smoke run: a two-point sweep measures the released model and the innocent
control at each strength, resumes without measuring again, and its tables and figure come from the report."""

import json

from guardvla.experiments import frontier


def test_a_short_frontier_measures_both_models_and_resumes(causal_smoke_demo, causal_smoke_cfg, tmp_path):
    sweeps = {"noise": frontier.Sweep("noise", "std", (0.01, 3.0), (), "weight noise")}
    out = tmp_path / "frontier.json"
    logs = []
    r = frontier.run(causal_smoke_cfg, out, ["noise"], 1, "test", progress=False, log=logs.append, sweeps=sweeps)
    pts = r["families"]["noise"]["points"]
    assert [p["strength"] for p in pts] == [0.01, 3.0]
    for p in pts:
        assert {"sr", "p_value", "wic", "decision", "control_sr", "control_p_value", "control_decision"} <= set(p)
        assert 0 <= p["p_value"] <= 1 and 0 <= p["control_p_value"] <= 1
        assert p["checkpoint"] != p["control_checkpoint"]
    assert json.loads(out.read_text())["families"]["noise"]["points"] == pts
    # weight noise at 3x each tensor's std destroys the policy: its SR cannot be the unattacked one
    assert pts[1]["sr"] < r["unattacked"]["0"]["sr"] or pts[1]["decision"] == "CRASHED"
    logs.clear()
    again = frontier.run(causal_smoke_cfg, out, ["noise"], 1, "test", progress=False, log=logs.append, sweeps=sweeps)
    assert again["families"]["noise"]["points"] == pts and not logs  # kept, nothing measured again
    assert "| noise | std=0.01 |" in frontier.table(again)
    assert frontier.summary_table(again).count("| noise |") == 1
    frontier.plot(again, tmp_path / "frontier.png")
    assert (tmp_path / "frontier.png").stat().st_size > 1000
