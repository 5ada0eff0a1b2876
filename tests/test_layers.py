"""The import layering of the design notes, checked on the source of every module.

Every ``import`` and ``from ... import`` of every module of ``stagehil/`` and ``drivers/`` is
read with ``ast`` (also the ones inside functions and under ``if TYPE_CHECKING:``, relative
imports resolved) and checked against the layers and rules below, which are data. Nothing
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
    "core": (
        "stagehil",
        "stagehil.errors",
        "stagehil.validate",  # the numeric core's argument checks
        "stagehil.hysteresis",
        "stagehil._kpjit",
        "stagehil.plant",
        "stagehil.dynamics",  # the identified linear dynamics
        "stagehil.margins",  # stability margins on them
        "stagehil.excitation",
        "stagehil.reference",
        "stagehil.metrics",
        "stagehil.control",
    ),
    "loop": ("stagehil.loop", "stagehil.cycle", "stagehil.safety", "stagehil.daq", "stagehil.amplifier"),
    "wire": ("stagehil.protocol", "stagehil.client", "stagehil.auth"),  # auth: CURVE keys, allow-lists, ZAP
    "offline": (
        "stagehil.identify",
        "stagehil.simulate",
        "stagehil.tune",
        "stagehil.reproduce",
        "stagehil.record",
        "stagehil.report",
        "stagehil.benchloop",
        "stagehil.progress",  # the long offline functions' progress callback
        "stagehil.scope",  # the live plot client (Qt: the optional `scope` extra)
        "stagehil.moves",  # point-to-point moves, shared by the positioners below
        "stagehil.ioc",  # the EPICS IOC, a client of the daemon (caproto: the optional `epics` extra)
        "stagehil._ioc_server",  # its PVs, imported only when it runs
        "stagehil.bluesky",  # the ophyd-async device, a client of the daemon (the optional `bluesky` extra)
    ),
    "daemon": ("stagehil.daemon",),  # a module now, a package (stagehil/daemon/) later: both
    "shell": ("stagehil.config", "stagehil.log", "stagehil.systemd"),
    "cli": ("stagehil.cli",),
    "drivers": ("stagehil_sim", "stagehil_pci1710", "stagehil_mdt69x"),  # each package under drivers/
}


@dataclass(frozen=True)
class Rule:
    """What the modules of ``applies_to`` may import (of the modules in ``LAYERS``).

    Names are layers or modules. ``allowed``: a whitelist (None: anything not ``forbidden``).
    """

    name: str
    applies_to: frozenset[str]
    allowed: frozenset[str] | None = None
    forbidden: frozenset[str] = frozenset()


STAGEHIL_LAYERS = frozenset(LAYERS) - {"drivers"}

RULES: tuple[Rule, ...] = (
    Rule(
        "the numeric core imports nothing from stagehil outside the core (no loop, cycle, "
        "safety, daq, config, protocol, client, daemon, driver, offline or shell module)",
        applies_to=frozenset({"core"}),
        allowed=frozenset({"core"}),
    ),
    Rule(
        "the loop layer (loop, cycle, safety, daq) imports only the core, config and log",
        applies_to=frozenset({"loop"}),
        allowed=frozenset({"core", "loop", "stagehil.config", "stagehil.log"}),
    ),
    Rule(
        "config, log and systemd import only the core (the loop imports config and log, so "
        "they may not reach above it)",
        applies_to=frozenset({"shell"}),
        allowed=frozenset({"core", "shell"}),
    ),
    Rule(
        "the wire (protocol, client, auth) imports no daemon, no offline tool and no cli",
        applies_to=frozenset({"wire"}),
        forbidden=frozenset({"daemon", "offline", "cli"}),
    ),
    Rule(
        "an offline tool imports no daemon and no cli",
        applies_to=frozenset({"offline"}),
        forbidden=frozenset({"daemon", "cli"}),
    ),
    Rule(
        "the daemon imports anything but the cli",
        applies_to=frozenset({"daemon"}),
        forbidden=frozenset({"cli"}),
    ),
    Rule(
        "a driver imports only stagehil.errors, stagehil.daq and the core (never the daemon, "
        "the cli or an offline tool)",
        applies_to=frozenset({"drivers"}),
        allowed=frozenset({"core", "stagehil.daq", "stagehil.amplifier", "drivers"}),
    ),
    Rule(
        "nothing but stagehil.cli imports stagehil.cli",
        applies_to=frozenset(LAYERS) - {"cli"},
        forbidden=frozenset({"cli"}),
    ),
    Rule(
        "stagehil finds drivers through the stagehil.drivers entry points and never imports one",
        applies_to=STAGEHIL_LAYERS,
        forbidden=frozenset({"drivers"}),
    ),
)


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


def violations(module: str, source: str, *, path: str, is_package: bool, known: frozenset[str]) -> list[str]:
    """One message per (import, broken rule) of ``module``: the file and line, the import,
    the module and layer on both sides, and the rule."""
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
            continue
        names = _names(imp.target)
        for rule in RULES:
            if not (_names(module) & rule.applies_to):
                continue
            if rule.allowed is not None and not (names & rule.allowed):
                out.append(f"{where} imports {imp.target} ({target_layer}): breaks the rule: {rule.name}")
            elif names & rule.forbidden:
                out.append(f"{where} imports {imp.target} ({target_layer}): breaks the rule: {rule.name}")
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


def test_a_core_module_importing_the_daemon_inside_a_function_is_caught():
    source = "import numpy as np\n\n\ndef f():\n    from stagehil.daemon import run_daemon\n    return run_daemon\n"
    (problem,) = _check("stagehil.plant", source)
    assert "stagehil/plant.py:5" in problem
    assert "`from stagehil.daemon import run_daemon`" in problem
    assert "stagehil.plant (core)" in problem and "imports stagehil.daemon (daemon)" in problem
    assert "the numeric core imports nothing from stagehil outside the core" in problem


def test_relative_imports_are_resolved():
    # in stagehil/control/pid.py, ``from ..daq import x`` is stagehil.daq and ``from . import _pid``
    # is stagehil.control._pid
    imps = imports_of("stagehil.control.pid", "from ..daq import x\nfrom . import _pid\n", is_package=False, known=KNOWN)
    assert [i.target for i in imps] == ["stagehil.daq", "stagehil.control._pid"]
    (problem,) = _check("stagehil.control.pid", "from ..daq import create_driver\n")
    assert "imports stagehil.daq (loop)" in problem
    assert _check("stagehil.control", "from ._pid import PIDCore\n", is_package=True) == []


def test_a_relative_import_beyond_the_top_package_is_an_error():
    with pytest.raises(ValueError, match="beyond the top-level package"):
        imports_of("stagehil.cycle", "from .. import x\n", is_package=False, known=KNOWN)


def test_from_package_import_submodule_is_the_submodule():
    (problem,) = _check("stagehil.protocol", "from stagehil import simulate, errors\n")
    assert "imports stagehil.simulate (offline)" in problem and "no offline tool" in problem


def test_blacklist_rules_and_the_cli_rule():
    assert _check("stagehil.daemon", "import stagehil.identify\nfrom stagehil.protocol import COMMANDS\n") == []
    problems = _check("stagehil.daemon", "from stagehil.cli import main\n")  # two rules broken
    assert [p.split(": breaks the rule: ")[1] for p in problems] == [
        "the daemon imports anything but the cli", "nothing but stagehil.cli imports stagehil.cli"]
    (problem,) = _check("stagehil.record", "from stagehil.daemon.jobs import x\n")
    assert "an offline tool imports no daemon" in problem
    assert _check("stagehil.cli", "from stagehil.daemon import run_daemon\nfrom stagehil.benchloop import x\n") == []


def test_a_module_of_the_future_daemon_package_is_the_daemon_layer():
    assert layer_of("stagehil.daemon.service") == "daemon"
    assert _check("stagehil.daemon.service", "from .jobs import x\nfrom ..cycle import Cycle\n", is_package=False) == []


def test_a_driver_may_use_the_driver_protocol_but_not_the_loop():
    assert _check("stagehil_sim.driver", "from stagehil.daq import Capabilities\nfrom stagehil.plant import x\n") == []
    (problem,) = _check("stagehil_sim.driver", "from stagehil.loop import LoopEngine\n")
    assert "a driver imports only stagehil.errors, stagehil.daq and the core" in problem
    problems = _check("stagehil.cycle", "import stagehil_sim\n")
    assert any("never imports one" in p for p in problems)


def test_an_unknown_module_or_one_in_no_layer_is_reported():
    (problem,) = _check("stagehil.loop", "from stagehil.nonesuch import x\n")
    assert "stagehil.nonesuch, which is in no layer" in problem
    (problem,) = _check("stagehil.newthing", "")
    assert "module stagehil.newthing is in no layer" in problem
