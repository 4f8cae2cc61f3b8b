"""`service.Estimator`, the in-process API: the README's example runs, and the estimator, the CLI and a
session give the same quaternions (≤ 1e-12 for the classical methods with the same chunking, ≤ 1e-6 for
an ONNX model across batch shapes)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from service import Estimator, cli
from service.api.settings import Settings
from service.core import simulate as sim
from service.core.alignment import align_sequence
from service.core.models import read_card, resolve_model_path
from service.core.segment import closed_form_bias, world_up_from_segment
from service.core.types import GroundTruth, ImuData, Sequence
from service.formats.estimates import read_estimate_csv
from service.formats.euroc import load_sequence
from tests.server import running_server

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_the_readme_example_runs():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- estimator-example -->\s*```python\n(.*?)```", text, re.DOTALL)
    assert block, "README has no estimator example"
    scope: dict = {}
    exec(compile(block.group(1), "README.md (estimator example)", "exec"), scope)  # noqa: S102
    assert scope["q"].shape == (scope["n"], 4)
    np.testing.assert_allclose(np.linalg.norm(scope["q"], axis=1), 1.0, atol=1e-9)
    assert scope["theta_mean_deg"] < 5.0


@pytest.fixture(scope="module")
def excerpt(euroc_root, tmp_path_factory) -> Path:
    """The first 20 s of V1_01_easy's ground-truth span, written as its own ASL folder."""
    seq = load_sequence(euroc_root / "V1_01_easy")
    t0 = seq.groundtruth.t_ns[0]
    k = int(np.searchsorted(seq.imu.t_ns, t0 + 20_000_000_000))
    j = int(np.searchsorted(seq.groundtruth.t_ns, seq.imu.t_ns[k - 1], side="right"))
    i0 = int(np.searchsorted(seq.imu.t_ns, t0))
    imu = ImuData(seq.imu.t_ns[i0:k], seq.imu.gyro_rad_s[i0:k], seq.imu.accel_m_s2[i0:k])
    gt = seq.groundtruth
    cut = Sequence("V1_01_20s", imu, GroundTruth(gt.t_ns[:j], gt.quat_wxyz[:j], gt.position_m[:j]))
    folder = tmp_path_factory.mktemp("excerpt") / "V1_01_20s"
    sim.write_asl(cut, folder)
    return folder


@pytest.mark.parametrize("method", ["sins-calibrated", "madgwick-calibrated", "orinet:tilt-recipe"])
def test_estimator_equals_the_cli(excerpt, tmp_path, method):
    assert cli.main(["evaluate", str(excerpt), "--method", method, "--calib-seconds", "2", "--quiet",
                     "--save-estimates", str(tmp_path)]) == 0
    cli_q = read_estimate_csv(tmp_path / "V1_01_20s" / f"{method.replace(':', '_')}.csv").quat_wxyz
    a = align_sequence(load_sequence(excerpt))
    bias = closed_form_bias(a, 2.0)
    rv = None
    if method.startswith("orinet:"):
        rv = read_card(resolve_model_path(method.split(":")[1])).accel_align_rotvec_rad()
    up = world_up_from_segment(a, 2.0, rv) if method != "sins-calibrated" else None
    est = Estimator(method, q0_wxyz=a.quat_gt_wxyz[0], gyro_bias_rad_s=bias, world_up=up)
    q = est.run(a.t_ns, a.gyro_rad_s, a.accel_m_s2)
    tol = 1e-6 if method.startswith("orinet:") else 1e-12  # ONNX float32 across batch shapes
    np.testing.assert_allclose(q, cli_q, rtol=0, atol=tol)


@pytest.mark.parametrize("method", ["sins-calibrated", "madgwick-calibrated", "orinet:tilt-recipe"])
def test_estimator_equals_a_session_with_the_same_chunking(excerpt, method):
    a = align_sequence(load_sequence(excerpt))
    q0, bias, n, chunk = a.quat_gt_wxyz[0], closed_form_bias(a, 2.0), 1500, 50
    est = Estimator(method, q0_wxyz=q0, gyro_bias_rad_s=bias)
    mine = []
    for i in range(0, n, chunk):
        mine.append(est.update(a.t_ns[i:i + chunk], a.gyro_rad_s[i:i + chunk], a.accel_m_s2[i:i + chunk]).quat_wxyz)
    mine.append(est.flush().quat_wxyz)
    mine = np.concatenate(mine)
    with running_server(Settings()) as srv, httpx.Client(base_url=srv.url, timeout=20) as http:
        r = http.post("/sessions", json={"initial_quaternion": q0.tolist(), "method": method, "gyro_bias": bias.tolist()})
        assert r.status_code == 201, r.text
        got = []
        with connect(f"{srv.ws_url}/sessions/{r.json()['session_id']}/stream", open_timeout=10) as ws:
            json.loads(ws.recv(timeout=10))
            for i in range(0, n, chunk):
                ws.send(json.dumps({"samples": [{"t_ns": int(a.t_ns[k]), "gyro": a.gyro_rad_s[k].tolist(),
                                                 "accel": a.accel_m_s2[k].tolist()} for k in range(i, i + chunk)]}))
                got += json.loads(ws.recv(timeout=20))["quaternions"]
            ws.send(json.dumps({"flush": True}))
            got += json.loads(ws.recv(timeout=20))["quaternions"]
    session = np.array([e["q"] for e in got])
    assert session.shape == mine.shape == (n, 4)
    np.testing.assert_allclose(mine, session, rtol=0, atol=1e-12)


def test_estimator_refuses_what_cannot_stream_and_a_stray_up():
    from service.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot run sample by sample"):
        Estimator("riann-calibrated")
    with pytest.raises(ConfigError, match="takes no world up"):
        Estimator("sins-calibrated", world_up=[0, 0, 1])
