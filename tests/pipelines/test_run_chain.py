"""run_chain.py stops at the first stage that cannot run, naming what is missing."""

from __future__ import annotations

import sys

import pytest

from pipelines.run_chain import CONFIGS, ChainConfig, StageError, _run, main, run_chain


def test_missing_checkpoint_is_named(tmp_path, capsys):
    cfg = ChainConfig(checkpoint=str(tmp_path / "no_ppo"))
    with pytest.raises(StageError, match="stage 'ppo': no checkpoint at .*no_ppo"):
        run_chain(cfg, tmp_path / "work")
    assert main(["--work", str(tmp_path / "w"), "--checkpoint", str(tmp_path / "none")]) == 1
    assert "run_chain: error: stage 'ppo'" in capsys.readouterr().err


def test_a_failing_command_is_named():
    with pytest.raises(StageError, match=r"stage 'replay' failed \(exit 3\)"):
        _run("replay", [sys.executable, "-c", "raise SystemExit(3)"])
    assert _run("ok", [sys.executable, "-c", "pass"]) >= 0


def test_large_config_is_paper_scale():
    assert CONFIGS["large"].episodes == 1000 and CONFIGS["large"].fit_steps >= 100 * CONFIGS["small"].fit_steps
    assert CONFIGS["small"].episodes < CONFIGS["large"].episodes
