"""The import layering of the design notes, checked on the source of every module.

Every ``import`` and ``from ... import`` of every module of ``stagehil/`` and ``drivers/`` is
read with ``ast`` (also the ones inside functions and under ``if TYPE_CHECKING:``, relative
imports resolved) and checked against the layers and their whitelists below, which are data:
each layer names what it may import, and anything else is a failure. Nothing
is imported to do it, so a module that would fail to import is still checked. A failure
names the file and line, the import statement, the modules and layers on both sides and the
rule broken. Imports made by name at run time
(``importlib.import_module``, entry points) are not seen: the controllers' registry and the
driver discovery are the two, and they stay inside their own layer and package.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# ---------------------------------------------------------------------------------------------
# The layers, as data. A module belongs to the layer of an entry that names it or one of its
# packages (``stagehil.control`` covers ``stagehil.control.pid``); the root package
# ``stagehil`` stands for its own ``__init__`` only (the version string).

PACKAGE = "stagehil"

LAYERS: dict[str, tuple[str, ...]] = {
    # what every layer may use: the version, the errors, the config, logging, sd_notify and the
    # compiled kernels' decorator and cache
    "foundation": ("stagehil", "stagehil.errors", "stagehil.config", "stagehil.log", "stagehil.systemd",
                   "stagehil.jit"),
    "numerics": ("stagehil.numerics",),
    "control": ("stagehil.control",),
    "runtime": ("stagehil.runtime",),
    "wire": ("stagehil.wire",),
    "workflows": ("stagehil.workflows",),
    "daemon": ("stagehil.daemon",),
    "facility": ("stagehil.facility",),
    "cli": ("stagehil.cli",),
    # the public import paths of outside code (design contract, docs): re-exports only
    "api": ("stagehil.hysteresis", "stagehil.daq", "stagehil.client", "stagehil.bluesky"),
    "drivers": ("stagehil_sim", "stagehil_pci1710", "stagehil_mdt69x"),  # each package under drivers/
}

ALLOWED: dict[str, frozenset[str]] = {
    # Layer -> what its modules may import, as layers or modules (a module of the same layer
    # is always allowed). A whitelist: anything not named is refused.
    "foundation": frozenset({"stagehil", "stagehil.errors"}),
    "numerics": frozenset({"stagehil", "stagehil.errors", "stagehil.jit"}),
    "control": frozenset({"numerics", "stagehil", "stagehil.errors", "stagehil.jit"}),
    "runtime": frozenset({"numerics", "control", "stagehil", "stagehil.errors", "stagehil.jit", "stagehil.config",
                          "stagehil.log"}),
    "wire": frozenset({"stagehil", "stagehil.errors"}),
    "workflows": frozenset({"numerics", "control", "runtime", "wire", "foundation"}),
    "daemon": frozenset({"numerics", "control", "runtime", "wire", "workflows", "foundation"}),
    # ... and the tracking metrics, so that the IOC's and the Bluesky device's error figures are
    # the daemon's (one TrackingTally, one sample mask): a pure numpy module, no loop
    "facility": frozenset({"wire", "stagehil", "stagehil.errors", "stagehil.config", "stagehil.log",
                           "stagehil.systemd", "stagehil.numerics.metrics"}),
    "cli": frozenset({"numerics", "control", "runtime", "wire", "workflows", "daemon", "facility", "foundation"}),
    "api": frozenset(),  # each alias its own target only: API_TARGETS
    # (the stage-model file: the ``model`` driver is the identified model run as a stage)
    "drivers": frozenset({"numerics", "stagehil.runtime.daq", "stagehil.runtime.amplifier", "stagehil.runtime.stagefile",
                          "stagehil", "stagehil.errors", "stagehil.jit", "drivers"}),
}

API_TARGETS: dict[str, tuple[str, ...]] = {
    # the design contract's KPModel.save / KPModel.load: the file through the stage-model file's
    # module, so that the numeric core itself does no I/O
    "stagehil.hysteresis": ("stagehil.numerics.hysteresis", "stagehil.numerics.stagemodel", "stagehil.runtime.stagefile"),
    "stagehil.daq": ("stagehil.runtime.daq",),
    "stagehil.client": ("stagehil.wire.client",),
    "stagehil.bluesky": ("stagehil.facility.bluesky",),
}
"""Each public alias and the one module it re-exports."""

WHY: dict[str, str] = {
    "foundation": "the foundation (errors, config, log, systemd, jit) imports only the errors",
    "numerics": "the numeric core imports nothing of stagehil but the errors and the kernels' decorator",
    "control": "a controller imports only the numeric core (and the errors, the kernels' decorator)",
    "runtime": "the runtime imports the numeric core, the controllers, config and log, nothing above",
    "wire": "the wire imports only the errors: a client of the daemon needs no numerics, runtime or config",
    "workflows": "a workflow imports the layers below it, never the daemon, the facility or the cli",
    "daemon": "the daemon imports the layers below it, never the facility or the cli",
    "facility": "a facility client imports only the wire, config, errors, log, systemd and the tracking "
                "metrics: it talks to the daemon, never to the loop",
    "cli": "the cli imports any layer but the public aliases",
    "api": "a public alias re-exports its own modules only (API_TARGETS)",
    "drivers": "a driver imports only the numeric core, the driver and amplifier protocols, the stage-model "
               "file, the errors and the kernels' decorator (never the daemon, the cli or a workflow)",
}


# ---------------------------------------------------------------------------------------------
# The check


def _covers(entry: str, module: str) -> bool:
    return module == entry or (entry != PACKAGE and module.startswith(entry + "."))


def layer_of(module: str) -> str | None:
    """The layer ``module`` is in, or None."""
    for layer, entries in LAYERS.items():
        if any(_covers(e, module) for e in entries):
            return layer
    return None


def _ours(module: str) -> bool:
    """A module of stagehil or of a driver package (what the rules speak of)."""
    tops = {PACKAGE} | {e.split(".")[0] for e in LAYERS["drivers"]}
    return module.split(".")[0] in tops


def _names(module: str) -> set[str]:
    """The names a rule may use for ``module``: its layer, itself and its packages (but not
    the root package, which stands for its own ``__init__`` only)."""
    parts = module.split(".")
    prefixes = {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
    return {layer_of(module) or "?", module} | (prefixes - {PACKAGE})


@dataclass(frozen=True)
class Import:
    line: int
    statement: str  # the source text of the statement
    target: str  # the module it imports (resolved)


def imports_of(module: str, source: str, *, is_package: bool, known: frozenset[str]) -> list[Import]:
    """Every import of ``module`` (its source ``source``), the relative ones resolved.

    ``from X import y`` imports ``X.y`` when that is a module of ``known``, else ``X``.
    """
    package = module if is_package else module.rpartition(".")[0]
    found = []
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                if node.level - 1 >= len(base):
                    raise ValueError(f"{module}:{node.lineno}: relative import beyond the top-level package")
                base = base[: len(base) - (node.level - 1)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            targets = [f"{origin}.{a.name}" if f"{origin}.{a.name}" in known else origin for a in node.names]
        else:
            continue
        text = ast.get_source_segment(source, node) or ""
        for target in dict.fromkeys(targets):
            found.append(Import(node.lineno, " ".join(text.split()), target))
    return sorted(found, key=lambda i: i.line)


def allowed(module: str, target: str) -> bool:
    """Whether ``module`` may import ``target`` (both in a layer): the same layer always; else
    ``target``, its layer or one of its packages is in the whitelist of ``module``'s layer. A
    public alias imports its own module only, and nothing of stagehil imports an alias."""
    layer, target_layer = layer_of(module), layer_of(target)
    if layer == "api":
        return target in API_TARGETS.get(module, ())
    if target_layer == "api":
        return False
    if target_layer == layer:
        return True
    return bool(_names(target) & ALLOWED[layer])


def violations(module: str, source: str, *, path: str, is_package: bool, known: frozenset[str]) -> list[str]:
    """One message per import of ``module`` that its layer's whitelist does not allow: the
    file and line, the import, the module and layer on both sides, and the rule."""
    layer = layer_of(module)
    if layer is None:
        return [f"{path}: module {module} is in no layer; add it to LAYERS in tests/test_layers.py"]
    out = []
    for imp in imports_of(module, source, is_package=is_package, known=known):
        if not _ours(imp.target):
            continue
        where = f"{path}:{imp.line}: {module} ({layer}) `{imp.statement}`"
        target_layer = layer_of(imp.target)
        if target_layer is None:
            out.append(f"{where} imports {imp.target}, which is in no layer (no such module, or one to add to LAYERS)")
        elif not allowed(module, imp.target):
            why = "nothing of stagehil imports a public alias (import the module it re-exports)" \
                if target_layer == "api" and layer != "api" else WHY[layer]
            out.append(f"{where} imports {imp.target} ({target_layer}): breaks the rule: {why}")
    return out


# ---------------------------------------------------------------------------------------------
# The modules


@dataclass(frozen=True)
class Module:
    name: str
    path: Path
    is_package: bool


def discover() -> list[Module]:
    """Every module of ``stagehil/`` and of the driver packages under ``drivers/``."""
    drivers = ROOT / "drivers"
    tops = [(ROOT / PACKAGE, ROOT)] + [(d, drivers) for d in sorted(drivers.iterdir()) if (d / "__init__.py").is_file()]
    found = []
    for top, base in tops:
        for path in sorted(top.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            found.append(Module(".".join(parts), path, is_package))
    return found


MODULES = discover()
KNOWN = frozenset(m.name for m in MODULES)


def test_the_modules_are_found():
    assert {"stagehil", "stagehil.errors", "stagehil.control.pid", "stagehil.cli", "stagehil_sim.driver"} <= KNOWN
    assert all(layer_of(m) is not None for m in KNOWN), sorted(m for m in KNOWN if layer_of(m) is None)


def test_every_layer_entry_names_a_module():
    for layer, entries in LAYERS.items():
        for entry in entries:
            assert any(_covers(entry, m) for m in KNOWN), f"LAYERS[{layer!r}] names {entry}, which is no module"


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.name)
def test_imports_follow_the_layers(module):
    problems = violations(
        module.name,
        module.path.read_text(encoding="utf-8"),
        path=str(module.path.relative_to(ROOT)),
        is_package=module.is_package,
        known=KNOWN,
    )
    assert not problems, "\n".join(problems)


# ---------------------------------------------------------------------------------------------
# The check itself catches what it should


def _check(module: str, source: str, *, is_package: bool = False) -> list[str]:
    return violations(module, source, path=f"{module.replace('.', '/')}.py", is_package=is_package, known=KNOWN)


def test_the_whitelists_name_layers_and_modules_that_exist():
    assert set(ALLOWED) == set(LAYERS) == set(WHY)
    for layer, names in ALLOWED.items():
        for name in names:
            assert name in LAYERS or any(_covers(name, m) for m in KNOWN), f"ALLOWED[{layer!r}] names {name}, which is nothing"
    assert set(API_TARGETS) == set(LAYERS["api"]) and {t for ts in API_TARGETS.values() for t in ts} <= KNOWN


def _a_module_of(layer: str) -> str:
    return sorted(m for m in KNOWN if layer_of(m) == layer)[-1]


BACK_EDGES = [(layer, other) for layer in LAYERS for other in LAYERS
              if other != layer and other not in ALLOWED[layer] and layer != "api"]


@pytest.mark.parametrize(("layer", "other"), BACK_EDGES, ids=[f"{a}->{b}" for a, b in BACK_EDGES])
def test_an_added_back_edge_fails(layer, other):
    """Every pair of layers the whitelists do not allow: an import from a module of the one into a
    module of the other, added at the top or inside a function, is reported."""
    module = _a_module_of(layer)
    # a module of the other layer that the whitelist does not name, where there is one
    unnamed = sorted(m for m in KNOWN if layer_of(m) == other and not _names(m) & ALLOWED[layer])
    target = unnamed[-1] if unnamed else _a_module_of(other)
    if _names(target) & ALLOWED[layer]:  # every module of the layer is one the whitelist names
        pytest.skip(f"{target} is named in {layer}'s whitelist")
    for source in (f"import {target}\n", f"def f():\n    from {target} import x\n    return x\n"):
        (problem,) = _check(module, source)
        assert f"{module} ({layer})" in problem and f"imports {target} ({other})" in problem, problem


def test_a_numerics_module_importing_the_daemon_inside_a_function_is_caught():
    source = "import numpy as np\n\n\ndef f():\n    from stagehil.daemon import run_daemon\n    return run_daemon\n"
    (problem,) = _check("stagehil.numerics.plant", source)
    assert "stagehil/numerics/plant.py:5" in problem
    assert "`from stagehil.daemon import run_daemon`" in problem
    assert "stagehil.numerics.plant (numerics)" in problem and "imports stagehil.daemon (daemon)" in problem
    assert WHY["numerics"] in problem


def test_relative_imports_are_resolved():
    # in stagehil/control/pid.py, ``from ..runtime.daq import x`` is stagehil.runtime.daq and
    # ``from . import _pid`` is stagehil.control._pid
    imps = imports_of("stagehil.control.pid", "from ..runtime.daq import x\nfrom . import _pid\n", is_package=False,
                      known=KNOWN)
    assert [i.target for i in imps] == ["stagehil.runtime.daq", "stagehil.control._pid"]
    (problem,) = _check("stagehil.control.pid", "from ..runtime.daq import create_driver\n")
    assert "imports stagehil.runtime.daq (runtime)" in problem
    assert _check("stagehil.control", "from ._pid import PIDCore\n", is_package=True) == []


def test_a_relative_import_beyond_the_top_package_is_an_error():
    with pytest.raises(ValueError, match="beyond the top-level package"):
        imports_of("stagehil.cli", "from .. import x\n", is_package=False, known=KNOWN)


def test_from_package_import_submodule_is_the_submodule():
    problems = _check("stagehil.wire.commands", "from stagehil.workflows import simulate, progress\n")
    assert [p.split(" imports ")[1].split(" ")[0] for p in problems] == ["stagehil.workflows.simulate",
                                                                        "stagehil.workflows.progress"]
    assert all(WHY["wire"] in p for p in problems)


def test_the_facility_talks_to_the_wire_only():
    assert _check("stagehil.facility.moves", "from stagehil.wire import client\nfrom stagehil import config, log\n") == []
    (problem,) = _check("stagehil.facility.ioc", "from stagehil.numerics.reference import BUILTINS\n")
    assert WHY["facility"] in problem
    (problem,) = _check("stagehil.facility.moves", "from stagehil.runtime.cycle import BASE_SIGNALS\n")
    assert "imports stagehil.runtime.cycle (runtime)" in problem


def test_the_cli_and_the_aliases():
    assert _check("stagehil.cli", "from stagehil.daemon import run_daemon\nfrom stagehil.workflows import benchloop\n") == []
    problems = _check("stagehil.daemon.service", "from stagehil.cli import main\n")
    assert [p.split(": breaks the rule: ")[1] for p in problems] == [WHY["daemon"]]
    assert _check("stagehil.daq", "from stagehil.runtime.daq import DaqDriver\n") == []
    (problem,) = _check("stagehil.daq", "from stagehil.runtime.loop import LoopEngine\n")
    assert WHY["api"] in problem
    (problem,) = _check("stagehil.workflows.simulate", "from stagehil.hysteresis import KPModel\n")
    assert "imports a public alias" in problem


def test_a_driver_may_use_the_driver_protocol_but_not_the_loop():
    assert _check("stagehil_sim.driver", "from stagehil.runtime.daq import Capabilities\n"
                                         "from stagehil.numerics.plant import x\n") == []
    (problem,) = _check("stagehil_sim.driver", "from stagehil.runtime.loop import LoopEngine\n")
    assert WHY["drivers"] in problem
    (problem,) = _check("stagehil.runtime.cycle", "import stagehil_sim\n")
    assert "imports stagehil_sim (drivers)" in problem


def test_an_unknown_module_or_one_in_no_layer_is_reported():
    (problem,) = _check("stagehil.runtime.loop", "from stagehil.nonesuch import x\n")
    assert "stagehil.nonesuch, which is in no layer" in problem
    (problem,) = _check("stagehil.newthing", "")
    assert "module stagehil.newthing is in no layer" in problem
