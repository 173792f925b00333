"""One module per ``workbench`` subcommand (see :mod:`workbench.cli`); shared argument checks."""

from __future__ import annotations

from pathlib import Path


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
