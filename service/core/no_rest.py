"""A model session that may have nothing measured: the card's own method, or its `none` method.

A model card can name what runs when nothing is measured (`classical.none`, `ModelCard.none_classical`:
the recipe's choice under the `none` protocol, e.g. VQF from the IMU's learned constant bias) beside its
own method (what runs with a bias from a rest or from the benchmark's window). A session created with no
bias and no rest to calibrate from cannot know which it will be: a calibration may still be uploaded
before the stream starts. `NoRestStart` holds both, started at the same state with the card's constant,
and decides at the first event:

- a calibration (`set_bias`, `set_world_up`) before the first sample (for a session that buffers its
  start, `AutoStart`: before that start): the card's own method runs, as if the session had been created
  with that bias;
- the first sample (or a flush) with nothing measured: the `none` method runs, as `orinet estimate
  --rest none` and `orinet evaluate --calibration none` run the card; a calibration uploaded later
  calibrates the `none` method (`set_bias`: a bias is given as the own method takes it, a rest's bias plus
  the own method's learned rest-to-flight offset `own_rest_offset_rad_s`; the `none` method gets it without
  that offset, decided under the same call, so no sample can come between; a world up is refused after the
  first sample, as every method refuses it).

A call the streamers refuse (a bad bias, up or sample) chooses nothing. A session stored by a version
without this class (its state the own method's) is restored as the own method (`runtime.durable`).

Both streamers stay in the object (the one not chosen never advances), so a snapshot restores either
without a rebuild hook. Stream = offline: once chosen, every call goes to the chosen streamer unchanged.
"""

from __future__ import annotations

import numpy as np

from service.core import catalogue
from service.core.segment import WORLD_UP_NONE
from service.core.streaming import Emitted, Samples, Streamer, validate_bias, validate_world_up
from service.errors import ConfigError, SessionError

OWN = "own"
NONE = "none"


def none_method_streamer(method: str, gains: dict, q0_wxyz: np.ndarray, gyro_bias_rad_s: np.ndarray,
                         world_up: np.ndarray | None = None) -> Streamer:
    """A card's `none` method (`ModelCard.none_classical`) as every path runs it: a method that takes a world up
    in `world_up` when one was measured, else in the `none` protocol's (+z of the initial state's world,
    `segment.WORLD_UP_NONE`), as `orinet evaluate --calibration none` runs it."""
    up = {"world_up": WORLD_UP_NONE.copy() if world_up is None else world_up} if catalogue.get(method).takes_world_up else {}
    return catalogue.make_streamer(method, q0_wxyz, gyro_bias_rad_s, **up, **gains)


class NoRestStart:
    """The card's method (`own`) or its `none` method (`none_method`), chosen at the first event.

    `own_name` / `none_name`: what each runs (for `running_method`). `own_rest_offset_rad_s`: the own
    method's learned rest-to-flight offset (its card's), which a bias given after the `none` method started
    is taken without. Both must lag alike (they are classical streamers: lag 0); accel is needed when either
    needs it."""

    def __init__(self, own: Streamer, none_method: Streamer, own_name: str, none_name: str,
                 own_rest_offset_rad_s: np.ndarray | None = None):
        if int(own.lag_samples) != int(none_method.lag_samples):
            raise ConfigError(f"a card's none method ({none_name}, lag {none_method.lag_samples}) must lag as its own "
                              f"method ({own_name}, lag {own.lag_samples})")
        self.own = own
        self.none_method = none_method
        self.own_name = own_name
        self.none_name = none_name
        self.chosen: str | None = None
        self.lag_samples = int(own.lag_samples)
        self.own_rest_offset_rad_s = (np.zeros(3) if own_rest_offset_rad_s is None
                                      else validate_bias(own_rest_offset_rad_s))

    # ---- the choice ----

    @property
    def needs_accel(self) -> bool:
        if self.chosen is not None:
            return bool(self._running().needs_accel)
        return bool(self.own.needs_accel or self.none_method.needs_accel)

    @property
    def runs_inline(self) -> bool:
        """Light enough for the service's event loop (`runtime.worker.Target.inline`) whichever runs."""
        return bool(getattr(self.own, "runs_inline", False) and getattr(self.none_method, "runs_inline", False))

    @property
    def running_method(self) -> str | None:
        """The method that runs (None before the first sample or calibration)."""
        return None if self.chosen is None else self.own_name if self.chosen == OWN else self.none_name

    def _running(self) -> Streamer:
        return self.own if self.chosen == OWN else self.none_method

    def _choose(self, measured: bool) -> Streamer:
        if self.chosen is None:
            self.chosen = OWN if measured else NONE
        return self._running()

    def note_measured(self) -> None:
        """A bias was measured before the start (an `AutoStart` that took one while buffering): the card's
        own method runs. After the choice it changes nothing."""
        self._choose(True)

    # ---- the Streamer protocol ----

    @property
    def bias_rad_s(self) -> np.ndarray:
        return np.asarray((self.own if self.chosen is None else self._running()).bias_rad_s, dtype=float)

    def set_bias(self, gyro_bias_rad_s: np.ndarray) -> None:
        """A bias as the own method takes it: to the own method (chosen now if nothing is), or to the
        running `none` method less the own method's rest-to-flight offset."""
        b = validate_bias(gyro_bias_rad_s)  # a refused bias chooses nothing
        if self.chosen == NONE:
            self.none_method.set_bias(b - self.own_rest_offset_rad_s)
            return
        self._choose(True).set_bias(b)

    def set_world_up(self, up: np.ndarray) -> None:
        validate_world_up(up, started=False)  # a refused up chooses nothing
        s = self.own if self.chosen is None else self._running()
        name = self.own_name if self.chosen in (None, OWN) else self.none_name
        if not hasattr(s, "set_world_up"):
            raise SessionError(f"method {name!r} takes no world up")
        s.set_world_up(up)
        self._choose(True)

    def _first(self, call):
        """`call(streamer)` on the none method as the first event; a call it refuses chooses nothing (the
        streamers check what they are given before they change)."""
        if self.chosen is not None:
            return call(self._running())
        self.chosen = NONE
        try:
            return call(self.none_method)
        except Exception:
            self.chosen = None
            raise

    def push(self, samples: Samples) -> Emitted:
        return self._first(lambda s: s.push(samples))

    def flush(self) -> Emitted:
        return self._first(lambda s: s.flush())


__all__ = ["NONE", "OWN", "NoRestStart", "none_method_streamer"]
