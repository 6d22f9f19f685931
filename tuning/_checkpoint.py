"""Checkpoints of a tuning run: one file, ``checkpoint.npz``, written atomically.

A checkpoint holds everything the next step depends on, bit for bit: the parameters,
the optimizer state, the RNG key, the step count, the number of skipped updates and
the history so far, plus the fingerprint of the configuration that produced it.
Arrays are stored in NPZ (float64 exactly); the rest (step, history, configuration,
tree structures) is JSON, whose floats round-trip exactly in Python, stored inside the
same NPZ as the byte array ``meta``. The file is written under a temporary name,
flushed to disk, and moved into place with ONE ``os.replace``: a reader sees either
the previous checkpoint or the new one, whole, never the arrays of one step beside the
step count and history of another. The JSON also records the names, shapes and dtypes
of the arrays, and loading refuses a file whose arrays do not match it.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import jax
import numpy as np

NPZ_NAME = "checkpoint.npz"
#: The metadata file of checkpoint format 1 (two files, renamed one after the other):
#: never written, and removed by a save that finds one left over.
JSON_NAME = "checkpoint.json"
FORMAT_VERSION = 2
_META = "meta"  # the NPZ entry holding the JSON metadata (uint8 bytes)


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged, or from another configuration."""


def _flatten(tree, prefix):
    leaves, treedef = jax.tree.flatten(tree)
    arrays = {f"{prefix}{i}": np.asarray(x) for i, x in enumerate(leaves)}
    return arrays, str(treedef)


def checkpoint_exists(directory) -> bool:
    """Whether ``directory`` holds a checkpoint file (its contents are checked on load)."""
    return (Path(directory) / NPZ_NAME).is_file()


def _manifest(arrays: dict) -> dict:
    return {k: [list(v.shape), v.dtype.str] for k, v in sorted(arrays.items())}


def save_checkpoint(directory, *, fingerprint: str, step: int, params, opt_state, key,
                    n_skipped: int, history: list[dict], config: dict) -> Path:
    """Write the checkpoint of ``step`` into ``directory`` (created if needed)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    p_arrays, p_def = _flatten(params, "params/")
    o_arrays, o_def = _flatten(opt_state, "opt/")
    arrays = {**p_arrays, **o_arrays, "key": np.asarray(key)}
    meta = {
        "format": FORMAT_VERSION,
        "fingerprint": fingerprint,
        "step": int(step),
        "n_skipped": int(n_skipped),
        "params_treedef": p_def,
        "opt_treedef": o_def,
        "n_params_leaves": len(p_arrays),
        "n_opt_leaves": len(o_arrays),
        "config": config,
        "history": history,
    }
    meta["arrays"] = _manifest(arrays)
    blob = np.frombuffer(json.dumps(meta, indent=1).encode(), dtype=np.uint8)
    tmp = d / (NPZ_NAME + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays, **{_META: blob})
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, d / NPZ_NAME)  # the one step that publishes the new checkpoint
    _fsync_directory(d)
    (d / JSON_NAME).unlink(missing_ok=True)  # format 1's metadata, if left over
    return d


def _fsync_directory(d: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _restore(template, arrays, prefix, n, what):
    leaves, treedef = jax.tree.flatten(template)
    if len(leaves) != n:
        raise CheckpointError(
            f"checkpoint {what} has {n} arrays; this configuration needs {len(leaves)}"
        )
    out = []
    for i, ref in enumerate(leaves):
        x = arrays[f"{prefix}{i}"]
        ref = np.asarray(ref)
        if x.shape != ref.shape:
            raise CheckpointError(
                f"checkpoint {what} array {i} has shape {x.shape}; expected {ref.shape}"
            )
        out.append(jax.numpy.asarray(x.astype(ref.dtype)))
    return jax.tree.unflatten(treedef, out)


def load_checkpoint(directory, *, fingerprint: str, params_template, opt_template) -> dict:
    """Read the checkpoint in ``directory``; raise :class:`CheckpointError` unless it was
    written by the same configuration (same ``fingerprint``).

    Returns:
        dict with ``step``, ``params``, ``opt_state``, ``key``, ``n_skipped``,
        ``history``, ``config``.
    """
    d = Path(directory)
    if not checkpoint_exists(d):
        raise CheckpointError(
            f"no checkpoint in {str(d)!r} (expected {NPZ_NAME}); run without --resume first"
        )
    try:
        with np.load(d / NPZ_NAME, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"damaged checkpoint in {str(d)!r}: {err}") from None
    if _META not in arrays:
        raise CheckpointError(
            f"checkpoint in {str(d)!r} has no metadata: it is format 1 (two files, "
            f"{NPZ_NAME} and {JSON_NAME}, which an interrupted save can leave from two "
            f"different steps); this version reads format {FORMAT_VERSION}: start afresh"
        )
    try:
        meta = json.loads(arrays.pop(_META).tobytes().decode())
    except (UnicodeDecodeError, ValueError) as err:
        raise CheckpointError(f"damaged checkpoint metadata in {str(d)!r}: {err}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        found = meta.get("format") if isinstance(meta, dict) else meta
        raise CheckpointError(
            f"checkpoint format {found!r}; this version reads {FORMAT_VERSION}"
        )
    if meta.get("arrays") != _manifest(arrays):
        raise CheckpointError(
            f"damaged checkpoint in {str(d)!r}: its arrays do not match its metadata "
            f"(written by step {meta.get('step')!r})"
        )
    if meta["fingerprint"] != fingerprint:
        raise CheckpointError(
            f"checkpoint in {str(d)!r} was written by another configuration (fingerprint "
            f"{meta['fingerprint'][:12]}…, this run {fingerprint[:12]}…): same robot, "
            "maneuver, stabilizer, weights, batch, seed and optimizer are needed to resume; "
            f"its configuration was {json.dumps(meta.get('config'))}"
        )
    params = _restore(params_template, arrays, "params/", meta["n_params_leaves"], "params")
    opt_state = _restore(opt_template, arrays, "opt/", meta["n_opt_leaves"], "optimizer state")
    return {
        "step": int(meta["step"]),
        "params": params,
        "opt_state": opt_state,
        "key": jax.numpy.asarray(arrays["key"]),
        "n_skipped": int(meta["n_skipped"]),
        "history": meta["history"],
        "config": meta["config"],
    }
