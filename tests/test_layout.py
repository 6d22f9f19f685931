"""The layers of the code base, read from the import statements of every module.

core (``jaxflex/_*.py``) <- tuning (``tuning/``, through ``import jaxflex`` only)
<- plot (``jaxflex/plot/``: figures, animation, the notebook explorer)
<- command line (``jaxflex/cli/`` and ``tuning/_cli.py``). No module imports from a
layer above its own, and nothing outside ``jaxflex`` reaches its private modules.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, anywhere in the file, relative imports resolved."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            found.add(module)
            # ``from . import x`` / ``from jaxflex import _x`` name submodules too.
            found.update(f"{module}.{alias.name}" for alias in node.names)
    return found


def _files(folder: str, pattern: str = "*.py"):
    return sorted((ROOT / folder).glob(pattern))


def _starts(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _private_jaxflex(module: str) -> bool:
    parts = module.split(".")
    return parts[0] == "jaxflex" and any(p.startswith("_") for p in parts[1:])


UI = ("matplotlib", "ipywidgets", "PIL")


def test_the_layout_is_found():
    """The globs below see the modules (so the other tests cannot pass on nothing)."""
    assert len(_files("jaxflex", "_*.py")) >= 15
    assert len(_files("jaxflex/plot")) >= 5
    assert len(_files("jaxflex/cli")) >= 4
    assert len(_files("tuning")) >= 8
    assert "jaxflex._controllers" in _imports(ROOT / "jaxflex" / "_simulate.py")


@pytest.mark.parametrize("path", _files("jaxflex", "_*.py"), ids=lambda p: p.name)
def test_core_imports_no_layer_above(path):
    above = [m for m in _imports(path)
             if _starts(m, ("jaxflex.plot", "jaxflex.cli", "tuning", *UI))]
    assert not above, f"{path.name} imports {above}"


@pytest.mark.parametrize("path", _files("jaxflex/plot"), ids=lambda p: p.name)
def test_plot_imports_no_command_line(path):
    above = [m for m in _imports(path) if _starts(m, ("jaxflex.cli", "tuning._cli"))]
    assert not above, f"plot/{path.name} imports {above}"


@pytest.mark.parametrize("path", _files("tuning"), ids=lambda p: p.name)
def test_tuning_uses_only_the_public_api(path):
    imports = _imports(path)
    private = [m for m in imports if _private_jaxflex(m)]
    assert not private, f"tuning/{path.name} imports {private}"
    if path.name != "_cli.py":  # the tune command is the command-line layer
        above = [m for m in imports if _starts(m, ("jaxflex.plot", "jaxflex.cli", *UI))]
        assert not above, f"tuning/{path.name} imports {above}"


def test_private_module_detection():
    """The rule's own check: it tells private modules from public ones."""
    assert _private_jaxflex("jaxflex._simulate")
    assert _private_jaxflex("jaxflex.plot._animate")
    assert not _private_jaxflex("jaxflex.plot")
    assert not _private_jaxflex("jaxflex")
