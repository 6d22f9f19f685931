"""Checkpoints of a tuning run: ``checkpoint.npz`` (arrays) + ``checkpoint.json`` (the rest).

A checkpoint holds everything the next step depends on, bit for bit: the parameters,
the optimizer state, the RNG key, the step count, the number of skipped updates and
the history so far, plus the fingerprint of the configuration that produced it.
Arrays are stored in NPZ (float64 exactly); the history goes to JSON, whose floats
round-trip exactly in Python. Both files are written to temporary names and moved
into place, so an interrupted write never leaves a half checkpoint behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint", "checkpoint_exists"]

NPZ_NAME = "checkpoint.npz"
JSON_NAME = "checkpoint.json"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged, or from another configuration."""


def _flatten(tree, prefix):
    leaves, treedef = jax.tree.flatten(tree)
    arrays = {f"{prefix}{i}": np.asarray(x) for i, x in enumerate(leaves)}
    return arrays, str(treedef)


def checkpoint_exists(directory) -> bool:
    d = Path(directory)
    return (d / NPZ_NAME).is_file() and (d / JSON_NAME).is_file()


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
    tmp_npz = d / (NPZ_NAME + ".tmp.npz")
    tmp_json = d / (JSON_NAME + ".tmp")
    with open(tmp_npz, "wb") as f:
        np.savez(f, **arrays)
    with open(tmp_json, "w") as f:
        json.dump(meta, f, indent=1)
    os.replace(tmp_npz, d / NPZ_NAME)
    os.replace(tmp_json, d / JSON_NAME)
    return d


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
            f"no checkpoint in {str(d)!r} (expected {NPZ_NAME} and {JSON_NAME}); run without "
            "--resume first"
        )
    try:
        with open(d / JSON_NAME) as f:
            meta = json.load(f)
        with np.load(d / NPZ_NAME) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise CheckpointError(f"damaged checkpoint in {str(d)!r}: {err}") from None
    if meta.get("format") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint format {meta.get('format')!r}; this version reads {FORMAT_VERSION}"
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
