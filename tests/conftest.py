"""Test configuration: the numerics the anchors set (float64, strict dtype promotion)
and :func:`jaxflex.configure`'s settings, the ones the ``jaxflex`` command runs with
(persistent compilation cache, XLA:CPU flags, single-threaded LAPACK, equinox's NaN
error mode)."""

import jax

import jaxflex

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
# One CPU device per test process: the README's test command runs two processes on
# the machine's cores already, and the tests that spread over several devices start
# their own subprocesses with a device count of their own.
jaxflex.configure(cpu_devices=1)

# Test modules that share compiled programs run on the same pytest-xdist worker (the
# README's test command runs two): tests/test_tuning.py tunes the closed-loop problem
# whose gradient tests/test_gradients.py compiles (shared in memory), and notebook 01's
# small reproduction is the same program as tests/test_reproduce.py's (shared through
# the persistent compilation cache). Every other module is a group of its own, so that
# its module-scoped fixtures run once.
_SHARED_GROUP = {"test_tuning": "test_gradients", "test_notebooks": "test_reproduce"}


# The groups with the most compile work start first: longest first keeps both workers
# busy to the end. The weights are each group's seconds in a fresh-cache run
# (--durations); the groups not listed follow in file order.
_GROUP_COST = {"test_montecarlo": 400, "test_reproduce": 330, "test_cli_tune": 300,
               "test_gradients": 250, "test_controllers": 140, "test_simulate": 120,
               "test_cli_end_to_end": 150, "test_distributed": 120, "test_explore": 100,
               "test_mechanics": 40}


def pytest_collection_modifyitems(config, items):
    import pytest

    if not config.pluginmanager.hasplugin("xdist"):
        return
    group = {}
    for item in items:
        stem = item.path.stem
        group[item] = _SHARED_GROUP.get(stem, stem)
        item.add_marker(pytest.mark.xdist_group(group[item]))
    order = {item: i for i, item in enumerate(items)}
    items.sort(key=lambda item: (-_GROUP_COST.get(group[item], 0), order[item]))
