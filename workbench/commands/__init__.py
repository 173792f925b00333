"""One module per ``workbench`` subcommand (see :mod:`workbench.cli`); shared argument checks."""

from __future__ import annotations

import argparse
from pathlib import Path


def estimator_list(text: str) -> tuple[str, ...]:
    """``--estimators``: a comma-separated list of registered estimator names."""
    from ..tactile.registry import UnknownEstimator, parse_estimator_names

    try:
        return parse_estimator_names(text)
    except UnknownEstimator as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_estimators(p: argparse.ArgumentParser, default: tuple[str, ...]) -> None:
    """The ``--estimators`` option, with ``default`` and every registered name in its help."""
    from ..tactile.registry import estimator_names

    p.add_argument(
        "--estimators",
        type=estimator_list,
        default=default,
        help="tactile estimators, comma-separated registered names: "
        f"{','.join(estimator_names())} (default: {','.join(default)})",
    )


def check_out_dir(path: Path, *, flag: str = "--out") -> Path:
    """Refuse, before any work is done, an output folder that cannot be one: an existing file
    (or a file among its parents). Returns ``path``; the folder is made by the writer."""
    from ..errors import OutputError

    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                what = "is" if q == p else f"has a parent {q} that is"
                raise OutputError(
                    f"{flag} {p}: expected a folder to write into, but it {what} an existing file"
                )
            break
    return p
