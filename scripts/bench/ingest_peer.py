#!/usr/bin/env python3
"""The Python peer of `alldaynav ingest` (issue 48): a straightforward script a robotics user
would write with the `mcap` and `mcap-ros2-support` readers, numpy and pyarrow.

It reads a ROS 2 MCAP recording (CompressedImage frames, Odometry, LaserScan, Twist), keeps
each JPEG as recorded (passthrough: no decode, as ours checks headers only), interpolates
the odometry pose at each frame's stamp, marks collisions from the nearest scan range, takes
the latest command at each frame, and writes frames and commands to Parquet (`--format
parquet`, default) or to Lance datasets with pylance (`--format lance`).

    python3 scripts/bench/ingest_peer.py FILE.mcap OUT_DIR [--format parquet|lance]

Needs: pip install mcap mcap-ros2-support numpy pyarrow [pylance]
"""
import argparse
import math
import pathlib
import shutil
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

IMAGE, ODOM, SCAN, CMD = "/camera/image/compressed", "/odom", "/scan", "/cmd_vel"
COLLISION_RANGE_M = 0.25


def stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mcap")
    ap.add_argument("out")
    ap.add_argument("--format", choices=["parquet", "lance"], default="parquet")
    # Without the scan topic the peer does less than ours (no collisions): the faster peer,
    # which BENCHMARKS.md's ratio is taken against.
    ap.add_argument("--no-scan", action="store_true", help="skip /scan (no collision column)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    frames_t, images = [], []
    odom_t, odom_xyyaw = [], []
    scan_t, scan_min = [], []
    cmd_t, cmd_vw = [], []
    with open(args.mcap, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages(
            topics=[IMAGE, ODOM, CMD] if args.no_scan else [IMAGE, ODOM, SCAN, CMD]
        ):
            if channel.topic == IMAGE:
                frames_t.append(stamp_ns(msg.header))
                images.append(bytes(msg.data))
            elif channel.topic == ODOM:
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
                odom_t.append(stamp_ns(msg.header))
                odom_xyyaw.append((p.x, p.y, yaw))
            elif channel.topic == SCAN:
                r = np.asarray(msg.ranges, dtype=np.float32)
                r = r[np.isfinite(r) & (r >= msg.range_min) & (r <= msg.range_max)]
                scan_t.append(stamp_ns(msg.header))
                scan_min.append(float(r.min()) if r.size else math.inf)
            else:
                cmd_t.append(message.log_time)
                cmd_vw.append((msg.linear.x, msg.angular.z))
    ft = np.asarray(frames_t, dtype=np.int64)
    order = np.argsort(ft, kind="stable")
    ft = ft[order]
    images = [images[i] for i in order]
    ot = np.asarray(odom_t, dtype=np.int64)
    o = np.asarray(odom_xyyaw, dtype=np.float64).reshape(-1, 3)
    oo = np.argsort(ot, kind="stable")
    ot, o = ot[oo], o[oo]
    x = np.interp(ft, ot, o[:, 0])
    y = np.interp(ft, ot, o[:, 1])
    # Yaw through its sine and cosine: the short way round across +-pi.
    yaw = np.arctan2(np.interp(ft, ot, np.sin(o[:, 2])), np.interp(ft, ot, np.cos(o[:, 2])))
    st = np.asarray(scan_t, dtype=np.int64)
    sm = np.asarray(scan_min, dtype=np.float32)
    j = np.searchsorted(st, ft, side="right") - 1
    collision = (j >= 0) & (sm[np.clip(j, 0, None)] < COLLISION_RANGE_M) if st.size else None
    ct = np.asarray(cmd_t, dtype=np.int64)
    c = np.asarray(cmd_vw, dtype=np.float64).reshape(-1, 2)
    k = np.clip(np.searchsorted(ct, ft, side="right") - 1, 0, None)
    frames = pa.table(
        {
            "obs_id": pa.array([f"robot-f{i:06}" for i in range(len(ft))]),
            "t": pa.array(ft // 1000, pa.timestamp("us")),
            "pose_x": pa.array(x.astype(np.float32)),
            "pose_y": pa.array(y.astype(np.float32)),
            "pose_yaw": pa.array(yaw.astype(np.float32)),
            "image": pa.array(images, pa.binary()),
            "image_format": pa.array(["jpeg"] * len(ft)),
        }
    )
    if collision is not None:
        frames = frames.append_column("collision", pa.array(collision))
    commands = pa.table(
        {
            "obs_id": frames["obs_id"],
            "linear": pa.array(c[k, 0].astype(np.float32)),
            "angular": pa.array(c[k, 1].astype(np.float32)),
        }
    )
    out = pathlib.Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    if args.format == "parquet":
        pq.write_table(frames, out / "frames.parquet")
        pq.write_table(commands, out / "commands.parquet")
    else:
        import lance

        lance.write_dataset(frames, out / "frames.lance")
        lance.write_dataset(commands, out / "commands.lance")
    print(f"{len(ft)} frames, {len(ft)} commands in {time.perf_counter() - t0:.3f} s")


if __name__ == "__main__":
    main()
