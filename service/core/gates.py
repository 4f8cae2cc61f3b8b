"""The one list of aggregation gates (the paper's Sec. III-B, eqs. 6–7).

How a step's N estimates (one per window the sample sits in) become its increment: `average` = their
mean; `dq_net` = the ΔQ_Net graph on them; `weighting` = w1·average + w2·ΔQ_Net (w1, w2 on the card).
The engine, the model card check, training, the service's schemas and the CLI all use this enum.
"""

from __future__ import annotations

from enum import StrEnum

from service.errors import ConfigError


class Gate(StrEnum):
    """How a step's N estimates become its increment."""

    AVERAGE = "average"
    DQ_NET = "dq_net"
    WEIGHTING = "weighting"

    @classmethod
    def parse(cls, value: str | Gate) -> Gate:
        """The gate named `value`; ConfigError listing the choices otherwise."""
        try:
            return cls(value)
        except ValueError:
            choices = ", ".join(g.value for g in cls)
            raise ConfigError(f"unknown gate {value!r}; choose one of {choices}") from None
