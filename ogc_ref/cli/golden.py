"""`ogc-ref golden check|export`."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub):
    p = sub.add_parser("golden", help="check ogc_ref against recorded golden cases, or export its own")
    gsub = p.add_subparsers(dest="golden_command", metavar="ACTION", required=True)

    c = gsub.add_parser(
        "check",
        help="compare ogc_ref with every case of DIR/manifest.json",
        description="Runs ogc_ref on the stored inputs of every case and compares every stored output "
        "and gradient with its stored tolerance. One row per quantity, then 'N passed, M failed'. "
        "Exits 1 if anything fails, including a case of a kind ogc_ref does not know.",
    )
    c.add_argument("dir", type=Path, help="folder with manifest.json, e.g. tiny_data/golden/official")
    c.add_argument("--only", nargs="+", metavar="KIND", help="check only these kinds (ops, or 'network')")
    c.add_argument("--exclude", nargs="+", metavar="KIND", help="leave these case kinds out")
    c.set_defaults(func=_check)

    e = gsub.add_parser(
        "export",
        help="write the golden cases recomputed by ogc_ref (float64 inputs) to OUT",
        description="Recomputes every case of SOURCE with ogc_ref on its inputs cast to float64 and "
        "writes them to OUT in the same format, so other implementations get a suite for every function.",
    )
    e.add_argument("out", type=Path, help="output folder (created)")
    e.add_argument("--source", type=Path, default=None, help="source set (default: the bundled official set)")
    e.add_argument("--only", nargs="+", metavar="KIND")
    e.add_argument("--exclude", nargs="+", metavar="KIND")
    e.set_defaults(func=_export)


def _check(args) -> int:
    from ogc_ref.golden.check import run_check

    return run_check(args.dir, only=args.only, exclude=args.exclude)


def _export(args) -> int:
    from ogc_ref.golden.export import run_export
    from ogc_ref.paths import tiny_data

    source = args.source or tiny_data() / "golden" / "official"
    return run_export(args.out, source, only=args.only, exclude=args.exclude)
