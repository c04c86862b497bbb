"""``tiltsil ulog2mcap``: the logs wing's own command (``tiltsil replay`` is registered by
``tiltsil.missions.cli``, since its ``--resimulate`` flies the log)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tiltsil.paths import check_out_dir


def register(subparsers) -> None:
    u = subparsers.add_parser("ulog2mcap", help="convert a PX4 ULog into a Foxglove-native MCAP (tiltsil's channel layout)",
                              description="Convert a PX4 ULog into a Foxglove-native MCAP with tiltsil's channel layout.")
    u.add_argument("ulog", help="PX4 ULog file (.ulg)")
    u.add_argument("--config", default=None, metavar="VEHICLE.toml", help="vehicle for thrust ratios, tilts, envelope margin and the 3D model")
    u.add_argument("--out", default=None, help="output .mcap file (default: next to the ULog)")
    u.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    u.set_defaults(func=_ulog2mcap)


def _ulog2mcap(args) -> int:
    from .recorder import clean
    from .ulog2mcap import convert

    if args.out is not None:
        check_out_dir(Path(args.out).parent)
    res = convert(args.ulog, args.out, config=args.config)
    for line in res.get("warnings", ()):
        print(f"tiltsil ulog2mcap: warning: {line}", file=sys.stderr)
    if args.json:
        print(json.dumps(clean(res)))
    else:
        print(f"wrote {res['mcap']} ({sum(res['channels'].values())} messages; absent: {', '.join(res['topics_absent']) or 'none'})")
    return 0
