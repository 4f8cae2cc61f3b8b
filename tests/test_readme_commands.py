"""Every command of README.md, run as a newcomer runs it (install → estimate → serve → stream → own IMU).

The command lines are read from the README's ```bash blocks, not copied here, so a README command that
breaks fails a test named by its line. Each `orinet …` line runs for real: the venv's `orinet`
(`Path(sys.executable).parent / "orinet"`) in a subprocess under bash (the block's own assignments,
e.g. `S="…"`, first), in one temporary folder that stands for the checkout a user works in (its
`models/` is a copy of the shipped models and `ORINET_MODELS_DIR` points at it, so `orinet export … --out
models/NAME` is `orinet:NAME` at once), with `$ORINET_EUROC` the EuRoC root (`euroc_root`: skipped with
the path when absent) and `$PUBLISHED` the OriNet authors' estimates. What a command reads and no README
command writes is made here: `phone.csv` in the README's column layout and a ROS 1 `run.bag` from
`service.core.simulate`, and `ROOT`, a tiny simulated root of the recordings the own-IMU commands name
(10 s at 100 Hz each). A command whose input another README command writes (`orinet score v1_01.csv`,
`orinet export RUN`, `--method orinet:NAME`) runs that one first. Each must exit 0 and write what the
README says it writes (the file, its header, its rows; the rows and figures it prints).

The other lines are run elsewhere, and the test says where: `make test`, `make check-install` (the
wheel, `pip install` in fresh venvs) and the Docker image by CI (`.ci/run`, `.ci/check_install.sh`),
`make serve` is `orinet serve`, which this test starts on a free port (`/health`, then the README's
WebSocket frames by hand against it). The README's other two python blocks run in tests/test_client.py
and tests/test_estimator.py.

Time: ~3 min on a 2-core VM. Two lines are long as written:
- `orinet train --variant paper --preset compact …` (~40 min, the README says) runs with `--epochs 1`
  added (an option of that command in docs/cli.md): the same data, stages, checkpoint and test-split
  Table IV, one epoch.
- `orinet evaluate $S --method orinet:compact-paper …` (5–7 min on 2 cores: a network rollout of one ONNX
  call per sample, and the GA) runs as written only with `ORINET_README_LONG=1`; otherwise it is skipped,
  saying so.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
ORINET = Path(sys.executable).parent / "orinet"
LONG_ENV = "ORINET_README_LONG"

# Long as written: (a regex on the command, the documented option(s) added, why). The option must be one
# that docs/cli.md lists for that command.
FAST_OPTIONS = [
    (r"^orinet train --variant paper --preset compact\b", "--epochs 1",
     "~40 min as written (the README says so); one epoch keeps every stage and the Table IV"),
]
# Long as written, with no documented faster option: run only with ORINET_README_LONG=1.
LONG_COMMANDS = [
    (r"^orinet evaluate \$S --method orinet:compact-paper\b",
     "5–7 min on 2 cores (a network rollout, one ONNX call per sample, and the 5 s GA)"),
]


# ---------------------------------------------------------------------------------------------
# The README's commands


@dataclass(frozen=True)
class Command:
    line: int  # README line number (1-based)
    section: str  # the heading above it
    text: str  # as written, continuation lines joined
    prelude: tuple[str, ...] = ()  # the assignments above it in the same block

    @property
    def code(self) -> str:
        """The command without its trailing `# …` comment."""
        return re.sub(r"\s+#\s.*$", "", self.text).strip()

    @property
    def comment(self) -> str:
        m = re.search(r"\s+#\s(.*)$", self.text)
        return m.group(1) if m else ""

    @property
    def argv(self) -> list[str]:
        return shlex.split(self.code)

    def option(self, name: str) -> str | None:
        a = self.argv
        return a[a.index(name) + 1] if name in a and a.index(name) + 1 < len(a) else None

    @property
    def sub(self) -> str:
        return self.argv[1] if self.argv[0] == "orinet" and len(self.argv) > 1 else ""

    @property
    def id(self) -> str:
        words = [w for w in self.argv[:2] if not w.startswith("$")]
        return f"line{self.line}-{'-'.join(words)}"


def readme_blocks(lang: str) -> list[tuple[int, str, list[tuple[int, str]]]]:
    """(first line, section, [(line number, line)]) of every ```lang block of the README."""
    out: list[tuple[int, str, list[tuple[int, str]]]] = []
    section, block, start = "", None, 0
    for n, line in enumerate(README.read_text(encoding="utf-8").splitlines(), start=1):
        if block is None:
            if line.startswith("#"):
                section = line.lstrip("#").strip()
            elif line.strip() == f"```{lang}":
                block, start = [], n
        elif line.strip() == "```":
            out.append((start, section, block))
            block = None
        else:
            block.append((n, line))
    assert block is None, f"README.md: the ```{lang} block at line {start} is not closed"
    return out


def readme_commands() -> list[Command]:
    cmds: list[Command] = []
    for _, section, lines in readme_blocks("bash"):
        prelude: list[str] = []
        pending, first = "", 0
        for n, raw in lines:
            if not pending and (not raw.strip() or raw.lstrip().startswith("#")):
                continue
            first = first or n
            if raw.rstrip().endswith("\\"):
                pending += raw.rstrip()[:-1] + " "
                continue
            text, pending = (pending + raw).strip(), ""
            if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=\S.*", text) and len(shlex.split(text)) == 1:
                prelude.append(text)
            else:
                cmds.append(Command(first, section, text, tuple(prelude)))
            first = 0
    return cmds


COMMANDS = readme_commands()
RUN = [c for c in COMMANDS if c.argv[0] == "orinet"]
ELSEWHERE = [c for c in COMMANDS if c.argv[0] != "orinet"]


def _long(cmd: Command) -> str | None:
    return next((why for rx, why in LONG_COMMANDS if re.search(rx, cmd.code)), None)


def _fast(cmd: Command) -> tuple[str, str] | None:
    return next(((opt, why) for rx, opt, why in FAST_OPTIONS if re.search(rx, cmd.code)), None)


def _marks(cmd: Command) -> list:
    marks = []
    if cmd.sub in ("train", "export"):
        marks += [pytest.mark.torch, pytest.mark.train, pytest.mark.slow]
    if _long(cmd):
        marks.append(pytest.mark.slow)
    return marks


# ---------------------------------------------------------------------------------------------
# Inputs no README command writes


def write_columns_csv(path: Path, columns: str, seed: int = 3) -> int:
    """A phone-like CSV (100 Hz, 20 s, 3 s at rest first) in the `--columns` layout, t in seconds; a `-`
    column holds a temperature. Returns the number of samples."""
    from service.core import simulate as sim

    seq = sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=20.0, rate_hz=100.0, seed=seed, name="phone")
    imu = seq.imu
    t0 = int(imu.t_ns[0])
    cells = {"t": [f"{(int(t) - t0) / 1e9:.9f}" for t in imu.t_ns], "-": ["25.0"] * len(imu.t_ns)}
    for i, axis in enumerate("xyz"):
        cells[f"g{axis}"] = [repr(float(v)) for v in imu.gyro_rad_s[:, i]]
        cells[f"a{axis}"] = [repr(float(v)) for v in imu.accel_m_s2[:, i]]
    roles = columns.split(",")
    header = ",".join("temp" if r == "-" else r for r in roles)
    rows = [",".join(cells[r][k] for r in roles) for k in range(len(imu.t_ns))]
    path.write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")
    return len(rows)


def write_ros1_bag(path: Path, topic: str, seed: int = 4) -> int:
    """A ROS 1 bag: sensor_msgs/Imu on `topic` (200 Hz, 20 s, 3 s at rest first, no orientation, as a bare
    driver publishes) and a std_msgs/String beside it. Returns the number of Imu messages."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from service.core import simulate as sim

    imu = sim.simulate(sim.SmoothMotion(rest_s=3.0), duration_s=20.0, rate_hz=200.0, seed=seed, name="bag").imu
    ts = get_typestore(Stores.ROS1_NOETIC)
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    V, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    imu_t, note_t = "sensor_msgs/msg/Imu", "std_msgs/msg/String"
    Imu = ts.types[imu_t]
    cov = np.zeros(9)
    cov[0] = -1.0  # no orientation estimate
    with Writer(path) as w:
        c_imu = w.add_connection(topic, imu_t, typestore=ts)
        c_note = w.add_connection("/note", note_t, typestore=ts)
        w.write(c_note, int(imu.t_ns[0]), ts.serialize_ros1(ts.types[note_t](data="takeoff"), note_t))
        for k, (t, g, a) in enumerate(zip(imu.t_ns.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist())):
            header = H(seq=k, stamp=T(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000), frame_id="imu")
            msg = Imu(header=header, orientation=Q(x=0.0, y=0.0, z=0.0, w=0.0), orientation_covariance=cov,
                      angular_velocity=V(x=g[0], y=g[1], z=g[2]), angular_velocity_covariance=np.zeros(9),
                      linear_acceleration=V(x=a[0], y=a[1], z=a[2]), linear_acceleration_covariance=np.zeros(9))
            w.write(c_imu, t + 1_000_000, ts.serialize_ros1(msg, imu_t))
    return len(imu.t_ns)


def write_sim_root(root: Path, names: list[str]) -> None:
    """A new user's recordings in the ASL layout (10 s at 100 Hz each, a 1 s rest first, one IMU's gyro
    and accelerometer biases), without split.json or sensor.yaml."""
    from service.core import simulate as sim

    for i, name in enumerate(names):
        seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=10.0, rate_hz=100.0, seed=20 + i, name=name,
                           accel_bias_m_s2=(0.05, -0.03, 0.0))
        sim.write_asl(seq, root / name, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
        for f in (root / name).rglob("sensor.yaml"):
            f.unlink()


def sim_root_names() -> dict[str, list[str]]:
    """For each relative `--data ROOT` of the README: the recordings its commands name (`--sequences
    A,B,C`, `ROOT/X`), in order."""
    roots: dict[str, list[str]] = {}
    for c in RUN:
        data = c.option("--data")
        if data and not data.startswith("$"):
            roots.setdefault(data, [])
    for c in RUN:
        data = c.option("--data")
        if data in roots and c.option("--sequences"):
            roots[data] += [s for s in c.option("--sequences").split(",") if s not in roots[data]]
        for tok in c.argv:
            head, _, name = tok.partition("/")
            if head in roots and name and "/" not in name and name not in roots[head]:
                roots[head].append(name)
    return roots


# ---------------------------------------------------------------------------------------------
# The workspace: one folder, every command run once


@dataclass
class Result:
    rc: int
    stdout: str
    stderr: str
    seconds: float
    script: str


@dataclass
class Workspace:
    dir: Path
    env: dict[str, str]
    results: dict[int, Result] = field(default_factory=dict)
    made: dict[str, int] = field(default_factory=dict)  # generated input → rows/samples

    def producers(self, cmd: Command) -> list[Command]:
        """The README commands that write what `cmd` reads (their `--out`; `orinet:NAME` ← `models/NAME`)."""
        outs = {}
        for c in RUN:
            if c.line < cmd.line and c.option("--out"):
                outs[c.option("--out").rstrip("/")] = c
        own = {cmd.option(o) for o in ("--out", "--out-bag", "--json")}
        needs = []
        for tok in cmd.argv[2:]:
            if tok in own:
                continue
            for part in tok.split(","):
                key = f"models/{part.split(':', 1)[1]}" if part.startswith("orinet:") else part.rstrip("/")
                if key in outs and outs[key] not in needs:
                    needs.append(outs[key])
        return needs

    def prepare(self, cmd: Command) -> None:
        """Write the inputs `cmd` names that no README command writes and that do not exist."""
        if cmd.sub != "estimate":
            return
        src = cmd.argv[2]
        path = self.dir / src
        if src.startswith("$") or path.exists() or any(c.option("--out") == src for c in RUN if c.line < cmd.line):
            return
        if cmd.option("--columns"):
            self.made[src] = write_columns_csv(path, cmd.option("--columns"))
        elif src.endswith(".bag"):
            self.made[src] = write_ros1_bag(path, cmd.option("--topic") or "/imu/data")
        else:
            pytest.fail(f"README.md:{cmd.line}: no way to make the input {src!r} of `{cmd.code}`")

    def run(self, cmd: Command, timeout_s: float = 600.0) -> Result:
        if cmd.line in self.results:
            return self.results[cmd.line]
        for dep in self.producers(cmd):
            r = self.run(dep)
            if r.rc != 0:
                pytest.fail(f"README.md:{dep.line} `{dep.code}`, which writes what README.md:{cmd.line} reads, "
                            f"exited {r.rc}:\n{r.stderr[-3000:]}")
        self.prepare(cmd)
        code = cmd.code
        fast = _fast(cmd)
        if fast:
            assert_documented(cmd, fast[0])
            code += " " + fast[0]
        assert code.startswith("orinet ")
        script = "\n".join(["set -euo pipefail", *cmd.prelude, shlex.quote(str(ORINET)) + code[len("orinet"):]])
        t0 = time.monotonic()
        try:
            p = subprocess.run(["bash", "-c", script], check=False, cwd=self.dir, env=self.env,
                               capture_output=True, text=True, timeout=timeout_s)
            res = Result(p.returncode, p.stdout, p.stderr, time.monotonic() - t0, script)
        except subprocess.TimeoutExpired as exc:
            res = Result(-1, str(exc.stdout or ""), f"timed out after {timeout_s:g} s", time.monotonic() - t0,
                         script)
        self.results[cmd.line] = res
        return res


def assert_documented(cmd: Command, options: str) -> None:
    """Each option added to a README command is one that docs/cli.md lists for that command."""
    usage = [ln for ln in (REPO / "docs" / "cli.md").read_text(encoding="utf-8").split("\n## ")
             if ln.startswith(f"`orinet {cmd.sub}`")]
    assert usage, f"docs/cli.md has no section for `orinet {cmd.sub}`"
    for opt in options.split():
        if opt.startswith("--"):
            assert f"`{opt}" in usage[0], (f"{opt}, added to README.md:{cmd.line}, is not in docs/cli.md's "
                                           f"`orinet {cmd.sub}`")


@pytest.fixture(scope="module")
def workspace(euroc_root: Path, tmp_path_factory) -> Workspace:
    work = tmp_path_factory.mktemp("readme")
    shutil.copytree(REPO / "models", work / "models")
    for root, names in sim_root_names().items():
        write_sim_root(work / root, names)
    env = {**os.environ, "ORINET_EUROC": str(euroc_root), "ORINET_MODELS_DIR": str(work / "models"),
           "ORINET_STATE_PATH": str(work / "state.sqlite"),
           "PATH": f"{ORINET.parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    return Workspace(work, env)


# ---------------------------------------------------------------------------------------------
# What each command writes and prints


def data_rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]


def check_estimate_file(path: Path, fmt: str, n: int | None) -> None:
    assert path.is_file(), f"{path.name} was not written"
    text = path.read_text(encoding="utf-8")
    rows = data_rows(path)
    assert rows, f"{path.name} has no rows"
    if n is not None:
        assert len(rows) == n, f"{path.name}: {len(rows)} rows for {n} samples"
    if fmt == "asl":
        assert text.startswith("#timestamp [ns],qw,qx,qy,qz\n")
        q = np.array([[float(v) for v in r.split(",")[1:]] for r in rows])
        assert q.shape[1] == 4 and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    elif fmt == "rpy":
        assert text.startswith("#timestamp [ns],roll [deg],pitch [deg],yaw [deg]\n")
        a = np.array([[float(v) for v in r.split(",")[1:]] for r in rows])
        assert a.shape[1] == 3 and np.all(np.abs(a[:, [0, 2]]) <= 180.0) and np.all(np.abs(a[:, 1]) <= 90.0)
    elif fmt == "tum":
        a = np.array([[float(v) for v in r.split()] for r in rows])
        assert a.shape[1] == 8 and np.all(np.diff(a[:, 0]) > 0)  # timestamp tx ty tz qx qy qz qw, seconds
        assert np.allclose(a[:, 1:4], 0.0) and np.allclose(np.linalg.norm(a[:, 4:], axis=1), 1.0, atol=1e-6)
    else:
        pytest.fail(f"unknown --format {fmt}")


def check_bag_copy(path: Path, topic: str, n: int | None) -> None:
    from rosbags.highlevel import AnyReader

    assert path.exists(), f"{path.name} was not written"
    quats, others = [], 0
    with AnyReader([path]) as r:
        for conn, _, raw in r.messages():
            if conn.topic == topic:
                o = r.deserialize(raw, conn.msgtype).orientation
                quats.append([o.w, o.x, o.y, o.z])
            else:
                others += 1
    assert quats and (n is None or len(quats) == n), f"{path.name}: {len(quats)} Imu messages on {topic}"
    assert np.allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-6), "the copy's Imu messages carry no orientation"
    assert others >= 1, "the bag's other topics were not copied"


def mean_rows(stdout: str) -> dict[str, float]:
    """`orinet evaluate`'s printed mean rows: method → θ_D mean (degrees)."""
    out = {}
    for ln in stdout.splitlines():
        cells = ln.split()
        if len(cells) > 2 and cells[0] == "mean":
            try:
                out[cells[1]] = float(cells[2])
            except ValueError:
                continue
    return out


def check_outputs(ws: Workspace, cmd: Command, res: Result) -> None:
    d = ws.dir
    if cmd.sub == "estimate":
        m = re.search(r"wrote (\d+) orientations \((\w+)\) to (\S+)", res.stdout + res.stderr)
        assert m, f"`orinet estimate` did not say what it wrote:\n{res.stdout}{res.stderr}"
        n, fmt = int(m.group(1)), cmd.option("--format") or "asl"
        assert m.group(2) == fmt and m.group(3) == cmd.option("--out")
        expected = ws.made.get(cmd.argv[2])
        check_estimate_file(d / cmd.option("--out"), fmt, expected if expected is not None else n)
        if cmd.option("--out-bag"):
            check_bag_copy(d / cmd.option("--out-bag"), cmd.option("--topic"), n)
    elif cmd.sub == "score":
        m = re.search(r"^theta_d_mean_deg\s+(\S+)$", res.stdout, re.MULTILINE)
        assert m and math.isfinite(float(m.group(1))), f"no θ_D mean printed:\n{res.stdout}"
    elif cmd.sub == "evaluate":
        methods = cmd.option("--method").split(",")
        if cmd.option("--published"):
            methods.append("orinet-published")
        if cmd.option("--json"):
            rows = json.loads((d / cmd.option("--json")).read_text(encoding="utf-8"))["rows"]
            seqs = [Path(t).name for t in cmd.argv[2:] if "/" in t and not t.startswith("-")]
            assert {r["sequence"] for r in rows} == {*seqs, "mean"}, rows
            assert {r["method"] for r in rows} == set(methods)
            assert all(math.isfinite(r["theta_d_mean_deg"]) for r in rows)
        else:
            means = mean_rows(res.stdout)
            assert set(means) == set(methods), f"mean rows {sorted(means)}, expected {methods}:\n{res.stdout}"
        figure = re.search(r"(\d+\.\d+)°\s*$", cmd.comment)
        if figure:  # the figure the README's comment gives is the one printed
            shown = {m: f"{v:.{len(figure.group(1).split('.')[1])}f}" for m, v in mean_rows(res.stdout).items()}
            assert figure.group(1) in shown.values(), f"README says {figure.group(1)}°, printed {shown}"
    elif cmd.sub == "train":
        run = d / cmd.option("--out")
        if cmd.option("--variant"):
            assert (run / "best.pt").is_file() and (run / "report.json").is_file()
            assert "teacher-forced Table IV" in res.stdout + res.stderr, "no Table IV printed after training"
        else:
            assert (run / "recipe.md").is_file()
            assert (run / "best.pt").is_file() or (run / "classical.json").is_file(), sorted(os.listdir(run))
    elif cmd.sub == "export":
        out = d / cmd.option("--out")
        card = json.loads((out / "model.json").read_text(encoding="utf-8"))
        assert card.get("variant") and (card["variant"] == "classical" or (out / "lstm.onnx").is_file()), card
    else:
        pytest.fail(f"README.md:{cmd.line}: `orinet {cmd.sub}` has no check of what it writes; add one here")


# ---------------------------------------------------------------------------------------------
# The tests


def test_the_readme_walks_a_newcomer_from_install_to_own_imu():
    """The README's bash blocks hold the path (install, estimate, evaluate, own IMU) and nothing this test
    cannot run or place."""
    subs = [c.sub for c in RUN]
    assert {"estimate", "evaluate", "score", "train", "export"} <= set(subs), subs
    assert any(c.argv[:2] == ["pip", "install"] for c in ELSEWHERE)
    assert any(c.argv[:2] == ["make", "serve"] for c in ELSEWHERE)
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 300, "README.md must stay ≤ 300 lines"


@pytest.mark.parametrize("cmd", [pytest.param(c, id=c.id, marks=_marks(c)) for c in RUN])
def test_readme_command_exits_0_and_writes_what_it_says(cmd: Command, workspace: Workspace, request):
    long = _long(cmd)
    if long and os.environ.get(LONG_ENV) != "1":
        pytest.skip(f"README.md:{cmd.line} takes {long}; run with {LONG_ENV}=1")
    if any(c.sub in ("train", "export") for c in (cmd, *workspace.producers(cmd))):
        pytest.importorskip("torch", reason="orinet train/export need the training extra")
    if "$PUBLISHED" in cmd.code:
        workspace.env["PUBLISHED"] = str(request.getfixturevalue("orinet_published_root"))
    res = workspace.run(cmd, timeout_s=1200.0 if long else 600.0)
    assert res.rc == 0, (f"README.md:{cmd.line} `{cmd.text}` exited {res.rc} ({res.seconds:.0f} s):\n"
                         f"{res.stdout[-2000:]}\n{res.stderr[-4000:]}")
    check_outputs(workspace, cmd, res)


def _text(rel: str) -> str:
    return (REPO / rel).read_text(encoding="utf-8")


def _make_recipe(target: str) -> str:
    m = re.search(rf"^{re.escape(target)}:.*\n((?:\t.*\n?)+)", _text("Makefile"), re.MULTILINE)
    assert m, f"Makefile has no target {target}"
    return m.group(1)


# What runs each README line that this test does not run, checked in the files that run it.
def _covered(cmd: Command) -> None:
    a, ci = cmd.argv, _text(".ci/run")
    if a[:2] == ["make", "serve"]:
        # `make serve` is `orinet serve` on HOST/PORT: test_orinet_serve_… below starts that
        assert "orinet serve --host $${HOST:-127.0.0.1} --port $${PORT:-8000}" in _make_recipe("serve")
    elif a[:2] == ["make", "test"] or a[:2] == ["make", "check-install"]:
        assert re.search(rf"^{re.escape(' '.join(a[:2]))}$", ci, re.MULTILINE), f"CI (.ci/run) does not run {a[:2]}"
        if a[1] == "check-install":
            assert "bash .ci/check_install.sh" in _make_recipe("check-install")
    elif a[:2] == ["make", "test-fast"]:
        assert "pytest" in _make_recipe("test-fast")
    elif a[:2] == ["pip", "install"]:
        install = _text(".ci/check_install.sh")
        assert re.search(r"^make check-install$", ci, re.MULTILINE)
        spec = a[-1]
        if spec == ".":  # the wheel from the checkout, with and without pins: the wheel check, in a fresh venv
            assert 'fresh_venv "$WORK/wheel" "$REPO/constraints.txt" "$REPO"' in install
            assert '"$1/bin/pip" install -q -c "$2" "$3"' in install
        elif spec == ".[train]":  # the training extra: make test's venv installs it, pinned
            assert "-c constraints.txt -e '.[train,test]'" in _make_recipe("$(STAMP)")
            assert re.search(r"^make test$", ci, re.MULTILINE)
        else:
            pytest.fail(f"README.md:{cmd.line}: nothing known runs `{cmd.code}`")
    elif a[0] == "docker":
        dockerfile = _text("Dockerfile")
        if a[1] == "build":
            assert "docker build --network host --build-arg BASE_IMAGE=local/python-base:bookworm -t orinet ." in ci
            assert "ARG BASE_IMAGE=python:3.11-slim-bookworm" in dockerfile  # the plain build's base
        elif a[1] == "run":
            assert re.search(r"docker run -d --rm --network host .*\borinet\)", ci) and ".ci/smoke.py" in ci
            assert "EXPOSE 8000" in dockerfile and "ORINET_STATE_PATH=/var/lib/orinet/" in dockerfile
        else:
            pytest.fail(f"README.md:{cmd.line}: nothing known runs `{cmd.code}`")
    else:
        pytest.fail(f"README.md:{cmd.line}: `{cmd.code}` is neither an orinet command nor one CI runs")


@pytest.mark.parametrize("cmd", [pytest.param(c, id=c.id) for c in ELSEWHERE])
def test_readme_line_this_test_does_not_run_is_run_by_ci_or_make(cmd: Command):
    _covered(cmd)


def test_readme_python_blocks_are_each_run_by_a_test():
    blocks = [("\n".join(t for _, t in lines), start) for start, _, lines in readme_blocks("python")]
    text = README.read_text(encoding="utf-8")
    for code, start in blocks:
        before = text.splitlines()[max(0, start - 3):start - 1]
        if any("<!-- client-example -->" in b for b in before):
            assert "<!-- client-example -->" in _text("tests/test_client.py")
        elif any("<!-- estimator-example -->" in b for b in before):
            assert "<!-- estimator-example -->" in _text("tests/test_estimator.py")
        else:
            assert "websockets.sync.client" in code, f"README.md:{start}: a python block no test runs"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_orinet_serve_answers_health_and_the_readme_websocket_frames(workspace: Workspace):
    """`orinet serve` (what `make serve` runs) on a free port: /health answers, then the README's
    WebSocket frames by hand stream one sample of a session and get its quaternion back."""
    import httpx

    port = _free_port()
    log = workspace.dir / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(ORINET), "serve", "--host", "127.0.0.1", "--port", str(port)],
                                cwd=workspace.dir, env=workspace.env, stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline, health = time.monotonic() + 60, None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                health = httpx.get(f"{base}/health", timeout=2)
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        assert health is not None, f"orinet serve did not answer /health (exit {proc.poll()}):\n{log.read_text()}"
        assert health.status_code == 200 and health.json()["status"] == "ok", health.text

        sid = httpx.post(f"{base}/sessions", timeout=10, json={
            "initial_quaternion": [1, 0, 0, 0], "method": "madgwick-calibrated",
            "gyro_bias": [-0.002, 0.021, 0.077]}).json()["session_id"]
        (code,) = [("\n".join(t for _, t in lines)) for _, _, lines in readme_blocks("python")
                   if "websockets.sync.client" in "\n".join(t for _, t in lines)]
        assert "ws://127.0.0.1:8000" in code
        code = code.replace("ws://127.0.0.1:8000", f"ws://127.0.0.1:{port}").replace("print(", "printed.append(")
        scope: dict = {"sid": sid, "printed": []}
        errors: list[BaseException] = []

        def run() -> None:
            try:
                exec(compile(code, "README.md (WebSocket frames by hand)", "exec"), scope)  # noqa: S102
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        t = threading.Thread(target=run, daemon=True)
        t.start()
        t.join(30)
        assert not t.is_alive(), "the README's WebSocket example got no reply within 30 s"
        assert not errors, errors
        hello, reply = (json.loads(p) for p in scope["printed"])
        assert hello["session_id"] == sid and "last_t_ns" in hello and "backlog" in hello
        (q,) = reply["quaternions"]
        assert q["t_ns"] == 1403715273262142976 and len(q["q"]) == 4
        assert math.isclose(float(np.linalg.norm(q["q"])), 1.0, abs_tol=1e-9)
    finally:
        proc.terminate()
        try:
            rc = proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait(5)
    assert rc == 0, f"orinet serve exited {rc} on SIGTERM:\n{log.read_text()[-3000:]}"
