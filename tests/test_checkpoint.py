"""The tuner's checkpoint file: exact round trip, atomic replacement, refusals.

Tiny synthetic pytrees only (no simulation). The kill tests run a save in a
subprocess whose ``os.replace`` is wrapped by the TEST to end the process with
``os._exit`` just before or just after the wrapped call, the crash points of a save,
and then check that what is on disk loads as one whole checkpoint, the old one or
the new one.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning._checkpoint import (
    JSON_NAME,
    NPZ_NAME,
    CheckpointError,
    checkpoint_exists,
    load_checkpoint,
    save_checkpoint,
)

ROOT = Path(__file__).resolve().parents[1]
FINGERPRINT = "f" * 64


def state(step: int) -> dict:
    """The checkpoint arguments of a synthetic run after ``step`` steps."""
    params = {"gain": jnp.full(3, 0.1 * step + 1.0 / 3.0), "t_s": (jnp.asarray(2.0 + step),)}
    opt_state = (jnp.asarray(step, jnp.int32), {"mu": jnp.arange(4.0) * step / 7.0})
    history = [{"step": k, "loss": 1.0 / (k + 3.0), "skipped": 0} for k in range(1, step + 1)]
    return dict(fingerprint=FINGERPRINT, step=step, params=params, opt_state=opt_state,
                key=jax.random.PRNGKey(step), n_skipped=step % 2, history=history,
                config={"seed": 3, "lr": 0.05})


def load(directory):
    s = state(0)
    return load_checkpoint(directory, fingerprint=FINGERPRINT, params_template=s["params"],
                           opt_template=s["opt_state"])


def assert_is_step(ck: dict, step: int) -> None:
    """``ck`` is exactly the checkpoint of ``step``: every part from the same save."""
    want = state(step)
    assert ck["step"] == step
    assert ck["n_skipped"] == want["n_skipped"]
    assert ck["history"] == want["history"]
    assert ck["config"] == want["config"]
    for part in ("params", "opt_state"):
        got, ref = jax.tree.leaves(ck[part]), jax.tree.leaves(want[part])
        assert len(got) == len(ref)
        for a, b in zip(got, ref):
            assert np.asarray(a).dtype == np.asarray(b).dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(ck["key"]), np.asarray(want["key"]))


def test_round_trip_is_exact_and_one_file(tmp_path):
    assert not checkpoint_exists(tmp_path)
    save_checkpoint(tmp_path, **state(2))
    assert checkpoint_exists(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [NPZ_NAME]
    assert_is_step(load(tmp_path), 2)
    save_checkpoint(tmp_path, **state(5))  # overwrites in place
    assert_is_step(load(tmp_path), 5)
    assert sorted(p.name for p in tmp_path.iterdir()) == [NPZ_NAME]


_KILLED_SAVE = textwrap.dedent(
    """
    import os, sys
    sys.path.insert(0, {tests!r})
    import test_checkpoint as t
    from tuning._checkpoint import save_checkpoint

    when = {when!r}
    real = os.replace

    def dying_replace(src, dst, *args, **kwargs):
        if when == "before":
            os._exit(17)
        real(src, dst, *args, **kwargs)
        os._exit(17)

    os.replace = dying_replace
    save_checkpoint({directory!r}, **t.state(8))
    print("the save finished without calling os.replace")
    """
)


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_save_killed_at_a_rename_leaves_one_whole_checkpoint(tmp_path, when):
    save_checkpoint(tmp_path, **state(3))
    code = _KILLED_SAVE.format(tests=str(ROOT / "tests"), directory=str(tmp_path), when=when)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 17, proc.stdout + proc.stderr
    # Killed before its rename, the save changed nothing; killed after it, the new
    # checkpoint is whole. Never the arrays of step 8 beside the step count of step 3.
    assert_is_step(load(tmp_path), 3 if when == "before" else 8)
    save_checkpoint(tmp_path, **state(9))  # the leftover temporary file is no obstacle
    assert_is_step(load(tmp_path), 9)


def test_a_torn_format_1_pair_is_refused_in_one_line(tmp_path):
    # What the two-file format left after a kill between its renames: the new arrays
    # beside the old step count and history.
    save_checkpoint(tmp_path, **state(8))
    with np.load(tmp_path / NPZ_NAME) as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
    np.savez(tmp_path / NPZ_NAME, **arrays)
    (tmp_path / JSON_NAME).write_text(json.dumps({"format": 1, "step": 3}))
    with pytest.raises(CheckpointError, match="format 1") as err:
        load(tmp_path)
    assert "\n" not in str(err.value)


def test_damaged_or_inconsistent_files_are_refused_in_one_line(tmp_path):
    save_checkpoint(tmp_path, **state(4))
    path = tmp_path / NPZ_NAME
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(CheckpointError, match="damaged") as err:
        load(tmp_path)
    assert "\n" not in str(err.value)
    # arrays that do not match the metadata stored with them
    path.write_bytes(good)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["params/0"] = np.zeros(5)
    np.savez(path, **arrays)
    with pytest.raises(CheckpointError, match="do not match its metadata") as err:
        load(tmp_path)
    assert "\n" not in str(err.value)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load(tmp_path / "elsewhere")
    path.write_bytes(good)
    with pytest.raises(CheckpointError, match="another configuration"):
        load_checkpoint(tmp_path, fingerprint="0" * 64, params_template=state(0)["params"],
                        opt_template=state(0)["opt_state"])
