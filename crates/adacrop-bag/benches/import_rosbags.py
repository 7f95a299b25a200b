#!/usr/bin/env python3
"""The baseline of benches/import.rs: the conversion of `adacrop import rosbag` done with the
`rosbags` and Pillow packages. Reads a rosbag2 bag (MCAP or sqlite3), deserialises the left and
right image messages (sensor_msgs/msg/Image rgb8/bgr8/mono8 or CompressedImage), pairs them by
header stamp within --max-skew-ms, decodes each pair, writes left/NNNNNN.png and
right/NNNNNN.png (Pillow's default PNG compression) and a dataset.json list of frames. No IMU
roll. Single-threaded. Prints `python_pairs_per_s <float>` (the time from opening the bag to the
written JSON, without the interpreter's start, the imports and building the typestore).
"""

import argparse
import io
import json
import sys
import time
from pathlib import Path

from PIL import Image
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

RAW_MODES = {"rgb8": ("RGB", "RGB"), "bgr8": ("RGB", "BGR"), "mono8": ("L", "L")}


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def decode(msg):
    if hasattr(msg, "encoding"):
        mode, raw = RAW_MODES[msg.encoding]
        img = Image.frombuffer(
            mode, (msg.width, msg.height), bytes(msg.data), "raw", raw, msg.step, 1
        )
    else:
        img = Image.open(io.BytesIO(bytes(msg.data)))
    return img.convert("RGB") if img.mode != "RGB" else img


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bag", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--left", required=True)
    ap.add_argument("--right", required=True)
    ap.add_argument("--max-skew-ms", type=float, default=5.0)
    ap.add_argument("--expect", type=int, default=None)
    ap.add_argument("--compress-level", type=int, default=None,
                    help="zlib level of the PNGs (Pillow's default, 6, when not given)")
    args = ap.parse_args()

    typestore = get_typestore(Stores.ROS2_HUMBLE)  # setup, like the imports: not timed
    start = time.perf_counter()
    (args.out / "left").mkdir(parents=True)
    (args.out / "right").mkdir(parents=True)
    sides = {args.left: [], args.right: []}
    # rosbags.rosbag2.Reader with the Humble typestore (the test bags embed only top-level
    # ros2msg schemas, which rosbags.highlevel.AnyReader would take over the store's types).
    with Reader(args.bag) as reader:
        conns = [c for c in reader.connections if c.topic in sides]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = typestore.deserialize_cdr(raw, conn.msgtype)
            sides[conn.topic].append((stamp_ns(msg), msg))
    left = sorted(sides[args.left], key=lambda m: m[0])
    right = sorted(sides[args.right], key=lambda m: m[0])

    # Pair each left with the nearest right stamp within the skew (both sorted).
    skew = args.max_skew_ms * 1e6
    frames = []
    j = 0
    for ts, lmsg in left:
        if j >= len(right):
            break
        while j + 1 < len(right) and abs(right[j + 1][0] - ts) <= abs(right[j][0] - ts):
            j += 1
        if abs(right[j][0] - ts) > skew:
            continue
        tr, rmsg = right[j]
        j += 1
        n = len(frames)
        names = {}
        for side, msg in (("left", lmsg), ("right", rmsg)):
            name = f"{side}/{n:06}.png"
            if args.compress_level is None:
                decode(msg).save(args.out / name)
            else:
                decode(msg).save(args.out / name, compress_level=args.compress_level)
            names[side] = name
        frames.append({"left": names["left"], "right": names["right"],
                       "stamp_ns": ts, "right_stamp_ns": tr, "roll_deg": None})
    (args.out / "dataset.json").write_text(json.dumps({"frames": frames}, indent=2))
    secs = time.perf_counter() - start
    if args.expect is not None and len(frames) != args.expect:
        print(f"wrote {len(frames)} pairs, expected {args.expect}", file=sys.stderr)
        return 1
    print(f"python_pairs {len(frames)}")
    print(f"python_pairs_per_s {len(frames) / secs:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
