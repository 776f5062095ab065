"""`ogc-ref data synth-sapien|synth-room|info`: generate the synthetic sets, describe a dataset."""

from __future__ import annotations

import json


def add_parser(sub):
    p = sub.add_parser("data", help="generate synthetic sets in the official layouts, or describe a dataset")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION", required=True)

    s = dsub.add_parser(
        "synth-sapien",
        help="SAPIEN-like articulated objects in the official SAPIEN (MultiBodySync) layout",
        description="Base + 1-4 moving parts (doors, drawers, lids, screens, lamp arms, sliding panes) on "
        "revolute/prismatic joints, 4 views with their own joint states and camera jitter, points in "
        "each view's camera frame. Deterministic: the same arguments give the same bytes.",
    )
    s.add_argument("out", help="output folder (created)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--n-train", type=int, default=60)
    s.add_argument("--n-val", type=int, default=10)
    s.add_argument("--n-test", type=int, default=24)
    s.add_argument("--n-points", type=int, default=512, help="points per view (official: 512)")
    s.set_defaults(func=_synth_sapien)

    r = dsub.add_parser(
        "synth-room",
        help="OGC-DR-like dynamic rooms in the official OGC-DR layout",
        description="4-8 solids on a floor, rigid motions over 4 frames (rotation +-10 deg about y/x/z "
        "w.p. 0.6/0.2/0.2, x-z shifts 0.02-0.04), FPS-subsampled surface points. Deterministic.",
    )
    r.add_argument("out", help="output folder (created)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--n-train", type=int, default=20)
    r.add_argument("--n-val", type=int, default=4)
    r.add_argument("--n-test", type=int, default=8)
    r.add_argument(
        "--n-points", type=int, default=2048, help="points per frame (OGC-DR: 2048; CPU preset: 1024)"
    )
    r.set_defaults(func=_synth_room)

    i = dsub.add_parser("info", help="layout, split sizes, shapes and label counts of a dataset")
    i.add_argument("data", help="dataset folder or bundled set name (sapien_tiny, ogcdr_tiny)")
    i.add_argument(
        "--allow-pickle", action="store_true", help="allow the pickled SAPIEN 'trans' (trusted files only)"
    )
    i.set_defaults(func=_info)


def _synth(module_name, args) -> int:
    """Run `ogc_ref.data.<module_name>.generate` with the shared split-size arguments."""
    import importlib

    gen = importlib.import_module(f"ogc_ref.data.{module_name}")
    splits = gen.generate(
        args.out,
        seed=args.seed,
        n_train=args.n_train,
        n_val=args.n_val,
        n_test=args.n_test,
        n_points=args.n_points,
    )
    print(f"wrote {args.out}: " + ", ".join(f"{k} {len(v)}" for k, v in splits.items()))
    return 0


def _synth_sapien(args) -> int:
    return _synth("synth_sapien", args)


def _synth_room(args) -> int:
    return _synth("synth_room", args)


def _info(args) -> int:
    import numpy as np

    from ogc_ref.data import open_dataset

    ds = open_dataset(args.data, allow_pickle=args.allow_pickle)
    info = {"root": str(ds.root), "kind": ds.kind, "splits": {}}
    for split in ("train", "val", "test"):
        try:
            items = ds.items(split)
        except (FileNotFoundError, ValueError):
            continue
        entry = {"items": len(items)}
        if items:
            d = ds.load_item(items[0])
            entry["first"] = ds.item_name(items[0])
            entry["pc"] = list(d["pc"].shape)
            entry["labels_per_view"] = [int(np.unique(s).size) for s in d["segm"]]
        info["splits"][split] = entry
    print(json.dumps(info, indent=1))
    return 0
