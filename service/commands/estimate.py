"""`orinet estimate INPUT --out FILE.csv`: the orientation of a recording without ground truth.

    orinet estimate ../shared/data/euroc/V1_01_easy/mav0/imu0/data.csv --out v1_01.csv
    orinet estimate run.bag --topic /imu/data --out run.csv --format tum --out-bag run_orientation.bag
    orinet estimate phone.csv --columns t,ax,ay,az,gx,gy,gz --rest 3 --init 1,0,0,0 --out phone_q.csv

INPUT: an ASL IMU CSV (`imu0/data.csv`), an ASL sequence folder or `.zip` (ground truth not needed), a
CSV with a column mapping (`--columns`, one role per column: t (seconds) or t_ns, gx gy gz (rad/s),
ax ay az (m/s²), - to skip), a ROS 1 bag file or a ROS 2 bag folder (`--topic` when it has several
sensor_msgs/Imu topics). What is done (rest, bias, start): `service.workflows.estimation`; the output's `#` header
says it. `--format asl` (default): `#timestamp [ns],qw,qx,qy,qz`, one row per input sample; `tum`:
`timestamp tx ty tz qx qy qz qw` in seconds (evo); `rpy`: roll, pitch, yaw in degrees
(`service.formats.estimates.RPY_CONVENTION`: aerospace Z-Y'-X''; the header says it). `--plot`: roll,
pitch and yaw in degrees against time (`service.formats.plotting.plot_rpy`). `--out-bag`: a copy of the
bag whose Imu messages carry the orientation and an orientation covariance
(`service.formats.rosbag.write_copy`, `service.workflows.estimation.orientation_covariance`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service.errors import ConfigError
from service.formats.estimates import RPY_CONVENTION, OutputFormat, write_estimate
from service.formats.imu_input import read_imu_input
from service.workflows.estimation import (
    INIT_ACCEL,
    REST_AUTO,
    RestChoice,
    check_method,
    estimate,
    orientation_covariance,
    parse_bias,
    parse_init,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, metavar="INPUT",
                   help="ASL IMU CSV, ASL folder or .zip, CSV with --columns, ROS 1 .bag or ROS 2 bag folder")
    p.add_argument("--out", type=Path, metavar="FILE.csv",
                   help="write the estimate here (needed unless --out-bag or --plot)")
    p.add_argument("--method", default="auto",
                   help="auto (default): the shipped default model, or a generic filter when the recording does "
                        "not look like the model's IMU (vqf-calibrated from the rest's bias, madgwick-calibrated "
                        "without a rest), with a warning saying why; orinet: the default model, forced; "
                        "orinet:NAME; or a streamable classical method")
    p.add_argument("--init", default=INIT_ACCEL, metavar="accel|w,x,y,z",
                   help="accel (default): levelled from the accelerometer over the rest, heading 0; or the "
                        "orientation w,x,y,z at the first sample")
    p.add_argument("--rest", default=REST_AUTO, metavar="auto|SECONDS|none",
                   help="auto (default): the rest found in the first 40 s (its mean gyro is the bias, as "
                        "`orinet evaluate --calibration rest`); SECONDS: the first SECONDS are a rest; none: no bias")
    p.add_argument("--bias", metavar="x,y,z",
                   help="use this gyro bias (rad/s, measured = true + b) as it is, instead of the rest's or the "
                        "model's; --bias 0,0,0 runs on the raw gyro")
    p.add_argument("--topic", help="the sensor_msgs/Imu topic of a bag (needed when it has several)")
    p.add_argument("--columns", metavar="t,gx,gy,gz,ax,ay,az",
                   help="a CSV's columns in order: t (s) or t_ns, gx gy gz, ax ay az, - to skip one")
    p.add_argument("--format", choices=[f.value for f in OutputFormat], default=OutputFormat.ASL.value,
                   help="asl (default): #timestamp [ns],qw,qx,qy,qz; tum: seconds, tx ty tz qx qy qz qw; "
                        f"rpy: #timestamp [ns],roll,pitch,yaw in degrees, {RPY_CONVENTION}".replace("%", "%%"))
    p.add_argument("--plot", type=Path, metavar="FILE.png",
                   help="draw roll, pitch and yaw in degrees against time (the --format rpy angles) as a PNG")
    p.add_argument("--out-bag", type=Path, metavar="DIR",
                   help="write a copy of the bag (ROS 2: a new folder; ROS 1: a new .bag file) whose Imu "
                        "messages carry the orientation")
    p.add_argument("--orientation-stddev", type=float, metavar="DEG",
                   help="the bag copy's orientation standard deviation per axis (default: from the method's "
                        "measured θ_D RMSE, models/RESULTS.json; zeros when unmeasured)")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    if args.out is None and args.out_bag is None and args.plot is None:
        raise ConfigError("give --out FILE.csv (and/or --out-bag for a bag input, --plot FILE.png)")
    check_method(args.method)  # bad options fail before any data is read
    parse_bias(args.bias)
    parse_init(args.init)
    RestChoice.parse(args.rest)
    inp = read_imu_input(args.input, columns=args.columns, topic=args.topic)
    if args.out_bag is not None and not inp.kind.is_bag:
        raise ConfigError(f"--out-bag needs a ROS bag input; {args.input} is a {inp.kind.value} input")
    for w in inp.warnings:
        print(f"warning: {w}", file=sys.stderr)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(inp.imu), file=sys.stderr, unit="sample", unit_scale=True, desc="estimate")

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.update(done - bar.n)

    try:
        res = estimate(inp.imu, args.method, args.init, args.rest, progress=progress, source=inp.source,
                       bias=args.bias)
    finally:
        if bar is not None:
            bar.close()
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.out is not None:
        write_estimate(args.out, res.t_ns, res.quat_wxyz, args.format,
                       inp.header_lines() + res.header_lines(args.format))
        print(f"wrote {len(res.t_ns)} orientations ({args.format}) to {args.out}")
    if args.plot is not None:
        from service.formats.plotting import plot_rpy  # matplotlib: only when asked

        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_rpy(res.t_ns, res.quat_wxyz, args.plot, title=f"{inp.source}: {res.resolved_method or res.method}")
        print(f"wrote the roll, pitch and yaw plot to {args.plot}")
    if args.out_bag is not None:
        from service.formats import rosbag  # for a bag only (0.3 s of imports)

        cov = orientation_covariance(res.resolved_method or args.method, args.orientation_stddev,
                                     same_imu=res.imu_matches)
        n = rosbag.write_copy(args.input, args.out_bag, inp.topic, res.quat_wxyz, cov)
        print(f"wrote the bag copy with {n} orientations on {inp.topic} to {args.out_bag}")
    return 0
