"""``workbench bag``: ROS 2 bags (sqlite3 or MCAP, no ROS install) to and from session folders.

  workbench bag export SESSION_DIR --out BAG [--storage sqlite3|mcap] [--topics MAPPING.toml]
  workbench bag import BAG --out SESSION_DIR [--topics MAPPING.toml] [--meta session.toml]
  workbench bag topics            print the default topic mapping (a MAPPING.toml to edit)

The topics and message types are listed in docs/session-format.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bag",
        help="export a session to a ROS 2 bag, or import a bag as a session",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="bag_command", metavar="ACTION", required=True)

    e = sub.add_parser("export", help="session folder -> ROS 2 bag")
    e.add_argument("session", type=Path, help="session folder")
    e.add_argument("--out", type=Path, required=True, help="bag folder to create")
    e.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3")
    e.add_argument("--topics", type=Path, default=None, help="topic mapping (TOML)")
    e.add_argument(
        "--image-format",
        choices=("compressed", "raw"),
        default=None,
        help="CompressedImage (the frame files as is) or rgb8 Image "
        "(default: the mapping's, compressed)",
    )
    e.set_defaults(func=run_export)

    i = sub.add_parser("import", help="ROS 2 bag -> session folder")
    i.add_argument("bag", type=Path, help="bag folder (or .db3/.mcap file)")
    i.add_argument("--out", type=Path, required=True, help="session folder to create")
    i.add_argument("--topics", type=Path, default=None, help="topic mapping (TOML)")
    i.add_argument(
        "--meta",
        type=Path,
        default=None,
        help="session.toml with [object] and [initial] for a bag without the session topic",
    )
    i.add_argument(
        "--time-origin",
        choices=("auto", "zero", "first"),
        default="auto",
        help="zero: t = stamp; first: t = stamp - first stamp; auto: zero for "
        "workbench bags, first otherwise",
    )
    i.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the output if it is already a session folder",
    )
    i.set_defaults(func=run_import)

    t = sub.add_parser("topics", help="print the default topic mapping as TOML")
    t.set_defaults(func=run_topics)


def _topics(path: Path | None, image_format: str | None = None):  # -> TopicMap
    import dataclasses

    from ..rosbag import TopicMap

    m = TopicMap.from_toml(path) if path is not None else TopicMap()
    if image_format is not None:
        m = dataclasses.replace(m, image_format=image_format)
    return m


def run_export(args: argparse.Namespace) -> int:
    from ..rosbag import export_bag

    counts = export_bag(
        args.session,
        args.out,
        storage=args.storage,
        topics=_topics(args.topics, args.image_format),
    )
    total = sum(counts.values())
    print(f"exported {args.session} -> {args.out} ({args.storage}): {total} messages")
    for topic, n in sorted(counts.items()):
        print(f"  {topic}: {n}")
    return 0


def run_import(args: argparse.Namespace) -> int:
    from ..rosbag import import_bag

    counts = import_bag(
        args.bag,
        args.out,
        topics=_topics(args.topics),
        meta=args.meta,
        time_origin=args.time_origin,
        overwrite=args.overwrite,
    )
    summary = ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "no samples"
    print(f"imported {args.bag} -> {args.out}: {summary}")
    return 0


def run_topics(args: argparse.Namespace) -> int:
    from ..rosbag import default_topics_toml

    print(default_topics_toml(), end="")
    return 0
