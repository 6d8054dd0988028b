"""Reading a flight log in each format the replay takes: this package's reader against rosbags' own.

The log (``--log``, or a wall-following flight simulated for ``--duration`` s, not timed) is copied with
rosbags' writer into a ROS 2 bag folder stored as MCAP and one stored as sqlite3 (the CDR payloads
unchanged). For each of the three, in one process:

- ``ours_s``: ``open_log(...).messages()``, every message decoded into the internal types, one at a time;
- ``ours_batched_s``: the same with ``odometry_batches=True`` (what the replay reads);
- ``rosbags_s``: rosbags' ``AnyReader`` reading and deserialising every message (its typed objects);
- ``ratio_vs_rosbags`` = ours_s / rosbags_s.

Run: ``.venv/bin/python benchmarks/reader_formats.py [--duration 120] [--log FILE]``. Last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def simulate(duration: float, out: Path) -> None:
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    simulate_to_log(SimConfig(tunnel="rome-sim", planner="wall-following", duration_s=duration, images=False,
                              seed=0, depth_rate_hz=10.0), out)


def to_bag(src: Path, bag: Path, storage: str) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    from tunnelreport.replay import contract as C

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with AnyReader([src]) as r, Writer(bag, version=8, storage_plugin=plugin) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=C.typestore()) for c in r.connections}
        for c, t, raw in r.messages():
            w.write(conns[c.id], t, raw)


def ours(path: Path, batched: bool) -> tuple[float, int]:
    from tunnelreport.replay.reader import open_log

    log = open_log(path)
    t0 = time.perf_counter()
    for _ in log.messages(odometry_batches=batched):
        pass
    return time.perf_counter() - t0, log.stats.messages


def rosbags(path: Path) -> tuple[float, int]:
    from rosbags.highlevel import AnyReader

    from tunnelreport.replay import contract as C

    n = 0
    t0 = time.perf_counter()
    with AnyReader([path], default_typestore=C.typestore()) as r:
        for c, _, raw in r.messages():
            r.deserialize(raw, c.msgtype)
            n += 1
    return time.perf_counter() - t0, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="simulated flight length (s)")
    ap.add_argument("--log", type=Path, default=None, help="an MCAP flight log to copy instead of simulating one")
    args = ap.parse_args()
    out: dict = {}
    with tempfile.TemporaryDirectory() as d:
        log = args.log or Path(d) / "flight.mcap"
        if args.log is None:
            simulate(args.duration, log)
        paths = {"mcap": log, "rosbag2_mcap": Path(d) / "bag_mcap", "rosbag2_sqlite3": Path(d) / "bag_db3"}
        to_bag(log, paths["rosbag2_mcap"], "mcap")
        to_bag(log, paths["rosbag2_sqlite3"], "sqlite3")
        ours(log, False)  # (imports, numba caches)
        for name, p in paths.items():
            t1, n1 = ours(p, False)
            tb, _ = ours(p, True)
            tr, nr = rosbags(p)
            out[name] = {"messages": n1, "rosbags_messages": nr, "ours_s": round(t1, 3), "ours_batched_s": round(tb, 3),
                         "rosbags_s": round(tr, 3), "ratio_vs_rosbags": round(t1 / tr, 3)}
            print(f"{name:16s} ours {t1:7.2f} s (odometry batched {tb:6.2f} s)   rosbags {tr:7.2f} s   "
                  f"ratio {t1 / tr:5.2f}   ({n1} messages; rosbags {nr})", file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
