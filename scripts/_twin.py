"""Another checkout's ``workbench`` in the same process, for the scripts that time this
checkout's code against it (``partial_speed.py``, ``foreign_speed.py``): two versions timed
alternately in one process share the machine's load alike, which two processes do not."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path
from typing import Any


def load_as(root: Path, name: str) -> Any:
    """The package ``workbench`` of checkout ``root`` imported as ``name`` (its submodules
    under that name too, so both checkouts' modules live in one process)."""
    spec = importlib.util.spec_from_file_location(
        name,
        root / "workbench" / "__init__.py",
        submodule_search_locations=[str(root / "workbench")],
    )
    if spec is None or spec.loader is None:
        raise SystemExit(f"{root}: no workbench package there")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def as_base(obj: Any, base: Any) -> Any:
    """The dataclass value ``obj`` rebuilt as the same-named class of package ``base``."""
    mod = sys.modules[type(obj).__module__.replace("workbench", base.__name__, 1)]
    cls = getattr(mod, type(obj).__name__)
    return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init})
