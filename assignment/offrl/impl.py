"""Loading an implementation of the student files: the reference (`solutions`), the student's
(`assignment`), or any folder that holds `filtered_bc.py`, `awr.py` and `iql.py` (and, for the optional
parts a course may assign, `awac.py`, `cql.py`, `rcbc.py`, `fqe.py`, `finetune.py`)."""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

STUDENT_MODULES = ("filtered_bc", "awr", "iql")  # the core student files, the one list of them
STUDENT_FILES = tuple(f"{name}.py" for name in STUDENT_MODULES)
# the optional parts' files: loaded only when an algorithm (or fine-tuning) needs one
OPTIONAL_MODULES = ("awac", "cql", "rcbc", "fqe", "finetune", "mopo", "bcq")
OPTIONAL_FILES = tuple(f"{name}.py" for name in OPTIONAL_MODULES)
ALL_MODULES = STUDENT_MODULES + OPTIONAL_MODULES
ALL_FILES = STUDENT_FILES + OPTIONAL_FILES


class ImplementationError(ImportError):
    """A student file that is missing or does not import; the message names the file and the cause."""


@dataclass(frozen=True)
class Implementation:
    source: Path
    filtered_bc: ModuleType
    awr: ModuleType
    iql: ModuleType

    optional: dict[str, ModuleType] = field(default_factory=dict, repr=False, compare=False)

    def module(self, name: str) -> ModuleType:
        """A core module, or an optional one imported (once) from the same folder, with that folder's `awr.py`."""
        if name in STUDENT_MODULES:
            return getattr(self, name)
        if name not in OPTIONAL_MODULES:
            raise ValueError(f"{name!r} is not a student file")
        if name not in self.optional:
            if not (self.source / f"{name}.py").is_file():
                raise ImplementationError(f"{self.source} has no {name}.py (an optional part: see HOMEWORK.md)")
            self.optional[name] = load_modules(self.source, (name,))[name]
        return self.optional[name]

    def __getattr__(self, name: str) -> ModuleType:  # `implementation.awac`, as for the core files
        if name in OPTIONAL_MODULES:
            return self.module(name)
        raise AttributeError(name)


def portable_name(impl: str | Path) -> str:
    """What a run's config.json records: `solutions` or `assignment` as such (a run folder that moves to another
    checkout still loads), any other folder as its absolute path."""
    return str(impl) if str(impl) in ("solutions", "assignment") else str(resolve(impl))


def resolve(impl: str | Path) -> Path:
    """`assignment`: the student files beside this package; `solutions`: the reference (instructors'
    checkout only); anything else is a path to a folder."""
    from offrl.data import kit_root

    if str(impl) == "assignment":
        path = Path(__file__).resolve().parents[1]
    elif str(impl) == "solutions":
        path = kit_root() / "solutions"
        if not path.is_dir():
            raise ImplementationError("this copy of the kit has no solutions/ folder: use --impl assignment or a path")
    else:
        path = Path(impl)
    path = path.expanduser().resolve()
    missing = [name for name in STUDENT_FILES if not (path / name).is_file()]
    if missing:
        raise ImplementationError(f"{path} is missing {', '.join(missing)}")
    return path


def load(impl: str | Path) -> Implementation:
    """Import the three student files from one folder, each as a fresh module."""
    path = resolve(impl)
    return Implementation(source=path, **load_modules(path, STUDENT_MODULES))


def load_modules(path: Path, names=STUDENT_MODULES) -> dict[str, ModuleType]:
    """Import some of the student files from `path`.

    The files import each other by plain name (`from awr import awr_weights`), so the folder goes first on
    sys.path while they load and any previously loaded student modules are forgotten before and after.
    """
    path = Path(path).resolve()
    modules = {}
    for name in ALL_MODULES:
        sys.modules.pop(name, None)
    sys.path.insert(0, str(path))
    try:
        for name in names:
            if not (path / f"{name}.py").is_file():
                raise ImplementationError(f"{name}.py is missing")
            try:
                modules[name] = importlib.import_module(name)
            except Exception as err:
                where = ""
                if isinstance(err, SyntaxError):
                    where = f" (line {err.lineno})"
                raise ImplementationError(
                    f"{path / (name + '.py')} does not import{where}: {type(err).__name__}: {err}",
                    path=str(path / f"{name}.py")) from err
    finally:
        sys.path.remove(str(path))
        for name in ALL_MODULES:
            sys.modules.pop(name, None)
    return modules
