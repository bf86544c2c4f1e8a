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
    code, err = _run(capsys, "data", "--preset", "quick", "--set", "env.tasks=drawer-clse")
    assert code == 2 and "unknown Meta-World task 'drawer-clse'" in err and err.count("\n") == 0


def test_missing_dataset(capsys, tmp_path):
    code, err = _run(capsys, "train", "--preset", "quick", "--dataset", str(tmp_path / "nope"), "--from-scratch",
                     "--set", f"output_dir={tmp_path}")
    assert code == 2 and "no dataset at" in err and err.count("\n") == 0


def test_checkpoint_of_another_family(capsys, tmp_path, quick_cfg, tiny_dataset):
    from guardvla.training.pipeline import backend_corpus
    from guardvla.training.trainer import train

    res = train(quick_cfg.train, quick_cfg.model, tiny_dataset, tmp_path / "m", seed=0,
                corpus=backend_corpus("metaworld"), progress=False)
    code, err = _run(capsys, "train", "--preset", "quick", "--dataset", str(tiny_dataset), "--init",
                     str(res.checkpoint), "--set", "model.family=adapter-compact", "--set", f"output_dir={tmp_path}")
    assert code == 2 and "is 'oft-compact', the run asks for 'adapter-compact'" in err


def test_eval_missing_checkpoint(capsys, tmp_path):
    code, err = _run(capsys, "eval", "--preset", "quick", "--checkpoint", str(tmp_path / "x"))
    assert code == 2 and "no GuardVLA checkpoint" in err


def test_console_script_lists_presets():
    out = subprocess.run([sys.executable, "-m", "guardvla.cli.main", "presets"], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["quick", "default"]


@pytest.mark.parametrize("cmd", ["presets", "data", "base", "train", "eval", "benign"])
def test_help(cmd):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
