"""The CLI turns user mistakes into one-line errors (exit 2), never a traceback."""

import subprocess
import sys

import pytest

from guardvla.cli.main import main


def _run(capsys, *argv):
    code = main(list(argv))
    err = capsys.readouterr().err.strip()
    return code, err


def test_unknown_preset(capsys):
    code, err = _run(capsys, "data", "--preset", "defualt")
    assert code == 2 and err.count("\n") == 0 and "did you mean 'default'" in err


def test_unknown_task(capsys):
    code, err = _run(capsys, "data", "--preset", "smoke", "--set", "env.tasks=drawer-clse")
    assert code == 2 and "unknown Meta-World task 'drawer-clse'" in err and err.count("\n") == 0


def test_missing_dataset(capsys, tmp_path):
    code, err = _run(capsys, "train", "--preset", "smoke", "--dataset", str(tmp_path / "nope"), "--from-scratch",
                     "--set", f"output_dir={tmp_path}")
    assert code == 2 and "no dataset at" in err and err.count("\n") == 0


def test_checkpoint_of_another_family(capsys, tmp_path, smoke_cfg, tiny_dataset):
    from guardvla.run.pipeline import backend_corpus
    from guardvla.training.trainer import train

    res = train(smoke_cfg.train, smoke_cfg.model, tiny_dataset, tmp_path / "m", seed=0,
                corpus=backend_corpus("metaworld"), progress=False)
    code, err = _run(capsys, "train", "--preset", "smoke", "--dataset", str(tiny_dataset), "--init",
                     str(res.checkpoint), "--set", "model.family=adapter-compact", "--set", f"output_dir={tmp_path}")
    assert code == 2 and "is 'oft-compact', the run asks for 'adapter-compact'" in err


def test_eval_missing_checkpoint(capsys, tmp_path):
    code, err = _run(capsys, "eval", "--preset", "smoke", "--checkpoint", str(tmp_path / "x"))
    assert code == 2 and "no GuardVLA checkpoint" in err


def test_console_script_lists_presets():
    out = subprocess.run([sys.executable, "-m", "guardvla.cli.main", "presets"], capture_output=True, text=True,
                         check=True).stdout.split()
    from guardvla.run.presets import PRESETS

    assert out == list(PRESETS) and out[:3] == ["smoke", "quick", "default"]


@pytest.mark.parametrize("cmd", ["presets", "data", "base", "train", "eval", "benign", "protect", "cotrain",
                                 "calibrate", "verify", "demo"])
def test_help(cmd):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0


def test_carriers_cli(capsys, tmp_path, tiny_dataset):
    assert main(["carriers", "list"]) == 0
    assert "stego-residual" in capsys.readouterr().out
    png = tmp_path / "x.png"
    assert main(["carriers", "show", "--dataset", str(tiny_dataset), "--out", str(png)]) == 0
    assert png.stat().st_size > 1000
    code, err = _run(capsys, "carriers", "show", "--carrier", "stego-residul", "--dataset", str(tiny_dataset), "--out",
                     str(png))
    assert code == 2 and "did you mean 'stego-residual'" in err
    code, err = _run(capsys, "carriers", "apply", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "w"),
                     "--secret", "0101")
    assert code == 2 and "has 4 bits" in err


def test_carriers_apply_writes_a_watermarked_copy(capsys, tmp_path, tiny_dataset):
    import numpy as np

    from guardvla import constants as K
    from guardvla.carriers import create_carrier
    from guardvla.data import format as F

    out = tmp_path / "wm"
    assert main(["carriers", "apply", "--dataset", str(tiny_dataset), "--out", str(out), "--mode", "owner",
                 "--no-progress"]) == 0
    src = F.read_episode(F.list_episodes(tiny_dataset)[0])
    dst = F.read_episode(F.list_episodes(out)[0])
    np.testing.assert_array_equal(src[K.ACTION], dst[K.ACTION])
    assert not np.array_equal(src[K.THIRD_PERSON], dst[K.THIRD_PERSON])
    bits = create_carrier("stego-residual").decode(dst[K.THIRD_PERSON])
    assert (bits == np.array([0, 1, 0, 1, 0, 1])).mean() > 0.95
    assert F.load_meta(out) == F.load_meta(tiny_dataset)
