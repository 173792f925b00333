"""``workbench bench`` calls every section the same way: each must accept ``quick``."""

from __future__ import annotations

import importlib
import inspect

import pytest

from workbench.bench import SECTIONS


@pytest.mark.parametrize("section,module,func", SECTIONS, ids=[s[0] for s in SECTIONS])
def test_every_section_takes_quick(section, module, func):
    f = getattr(importlib.import_module(module), func)
    params = inspect.signature(f).parameters
    assert "quick" in params, f"{module}.{func} is called with quick= by workbench bench"
    assert params["quick"].kind is inspect.Parameter.KEYWORD_ONLY
