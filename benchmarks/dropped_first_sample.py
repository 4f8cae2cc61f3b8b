"""A stream whose first interval is off: the default's `none` method offline and through the streamer a session
runs, on a flight as recorded and with the sample between its first two dropped.

    PYTHONPATH=. .venv/bin/python benchmarks/dropped_first_sample.py [FLIGHT]

VQF's fixed sampling time is the recording's median interval offline and the stream's first interval in a
session (the card names none): one sample dropped between a stream's first two doubles it for the whole
session. Mean θ_D after first-state alignment, the card's constant as the bias, the `none` protocol's up.
"""

from __future__ import annotations

import argparse

import numpy as np

from service.core import catalogue
from service.core.alignment import AlignedSequence, align_sequence
from service.core.metrics import score
from service.core.models import default_model_name, read_card, resolve_model_path
from service.core.segment import Protocol, calibrate
from service.core.streaming import Samples
from service.formats.euroc import load_sequence
from service.paths import euroc_root


def without_sample(a: AlignedSequence, k: int) -> AlignedSequence:
    keep = np.arange(len(a)) != k
    return AlignedSequence(a.name, a.t_ns[keep], a.gyro_rad_s[keep], a.accel_m_s2[keep], a.quat_gt_wxyz[keep])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("flight", nargs="?", default="MH_02_easy")
    args = p.parse_args(argv)
    card = read_card(resolve_model_path(default_model_name()))
    method, gains = card.none_classical
    a = align_sequence(load_sequence(euroc_root() / args.flight))
    print(f"{card.name}: under none {method}")
    for label, s in (("as recorded", a), ("sample 1 dropped", without_sample(a, 1))):
        cal = calibrate(s, Protocol.NONE, 2.0).with_bias(card.no_rest_bias_rad_s)
        offline = catalogue.run_offline(method, s, 2.0, gains, calibration=cal)
        streamer = catalogue.get(method).stream(s.quat_gt_wxyz[0], cal.gyro_bias_rad_s, cal.world_up, **gains)
        streamed = streamer.push(Samples(s.t_ns, s.gyro_rad_s, s.accel_m_s2)).quat_wxyz
        print(f"  {label}: offline {score(offline, s.quat_gt_wxyz)['theta_d_mean_deg']:.3f}°, "
              f"streamed {score(streamed, s.quat_gt_wxyz)['theta_d_mean_deg']:.3f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
