"""``fit`` under torchrun (DDP, gloo, 2 CPU processes): the one-process run, written by rank 0 alone,
resumable with another world size.

Tolerance: the ranks' runs are the one-process run in exact arithmetic (fbi_learn/distributed.py: the
same rows, the same random draws, evenly split loss shares), but not in float32: each rank's losses
average half the rows, gloo sums the two ranks' gradients, and half-size batched matmuls may block
their sums differently, so values differ by a few float32 roundings (~1e-7 relative) per operation, and
Adam carries them over the steps. rtol 1e-4 on the logged losses (written with 6 significant digits)
leaves room for that and none for a real difference: a wrong shard, other noise or unsynchronised
gradients move the loss by percents from step to step.
"""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest
import torch

from fbi_learn.config import make_config
from fbi_learn.distributed import DistContext, exactly_one_process
from fbi_learn.generative import make_targets
from fbi_learn.train import build_model, fit, model_dims

#: 16 rows: the 2 self-consistency rows (16 // bootstrap_every 8) and Flow2Tactile's 8 predicted rows
#: split evenly over 2 ranks; checkpoint (and validation) at 4: the resume point
EXTRA = ["train.batch_size=16", "train.log_every=1", "train.ckpt_every=4", "train.val_every=4",
         "flow2tactile.calibrate=false"]


def _losses(run, split: str = "train") -> dict[int, float]:
    rows = [r for r in csv.DictReader(open(run / "log.csv")) if r["split"] == split and r["name"] == "loss"]
    steps = [int(r["step"]) for r in rows]
    assert len(steps) == len(set(steps)), "a step was logged twice: only rank 0 may write the log"
    return {int(r["step"]): float(r["value"]) for r in rows}


@pytest.mark.parametrize("model", ["flow2tactile", "policy"])
def test_two_ranks_train_as_one_process_and_resume_with_one(model, tiny_store, tiny_overrides, fit_tiny, tmp_path):
    one = fit_tiny(tiny_store, tmp_path / "one", model, 8, EXTRA)
    ddp = tmp_path / "ddp"
    sets = [a for o in tiny_overrides + EXTRA + ["train.steps=4"] for a in ("--set", o)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "fbi_learn.cli", "fit", "--data", str(tiny_store), "--model", model, "--out", str(ddp),
           "--config", "default", "--no-progress", *sets]  # the dataclass defaults, as fit_tiny's (not the cpu preset)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("run written to") == 1
    assert len(list((ddp / "tb").iterdir())) == 1  # one TensorBoard writer: rank 0's
    want, got = _losses(one), _losses(ddp)
    assert sorted(got) == [1, 2, 3, 4]
    np.testing.assert_allclose([got[s] for s in got], [want[s] for s in got], rtol=1e-4)
    assert len({round(v, 3) for v in want.values()}) == len(want)  # the losses do move from step to step

    # the 2-rank checkpoint (unwrapped model state) continued in one process: the one-process run
    fit(tiny_store, ddp, make_config(ddp / "config.json", ["train.steps=8"]), resume=True, progress=False)
    got = _losses(ddp)
    np.testing.assert_allclose([got[s] for s in range(1, 9)], [want[s] for s in range(1, 9)], rtol=1e-4)
    # the EMA weights' validation losses (rank 0's at step 4, the resumed run's at 8); the weights themselves
    # are not compared: the attention's key biases have a zero gradient in exact arithmetic, so Adam turns
    # their rounding noise into steps of lr either way, which no output sees (softmax ignores them)
    for step in (4, 8):
        np.testing.assert_allclose(_losses(ddp, "val")[step], _losses(one, "val")[step], rtol=1e-4)


def test_a_rank_holds_its_rows_of_the_whole_batchs_targets(tiny_batch, tiny_overrides):
    store, ds, norm, _ = tiny_batch
    cfg = make_config(None, tiny_overrides + ["train.batch_size=16"], model="flow2tactile")
    torch.manual_seed(0)
    model = build_model(cfg, model_dims(cfg, store.arrays), norm).eval()
    nb = model.preprocess(ds.batch(np.arange(16) * 3))
    whole = make_targets(model, nb, cfg.gen, torch.Generator().manual_seed(5))
    assert whole.n_bootstrap == 2
    for rank in range(2):
        rows = DistContext(rank, 2, torch.device("cpu")).rows(16)
        np.testing.assert_array_equal(rows, np.arange(rank, 16, 2))
        part_nb = {k: v[torch.as_tensor(rows)] for k, v in nb.items()}
        part = make_targets(model, part_nb, cfg.gen, torch.Generator().manual_seed(5), rows, 16)
        assert part.n_bootstrap == 1  # row 0 or row 1 of the whole batch
        for name in ("x_t", "t", "d", "x0", "x1"):
            torch.testing.assert_close(getattr(part, name), getattr(whole, name)[rows], rtol=0, atol=0, msg=name)
        torch.testing.assert_close(part.v_target, whole.v_target[rows], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="multiple of the 2 processes"):
        DistContext(0, 2, torch.device("cpu")).rows(15)
    assert exactly_one_process(cfg, 2) and not exactly_one_process(cfg, 4)  # 16 rows, 2 SC rows
