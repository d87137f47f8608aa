"""The novel-surface threshold: an explicit setting, the calibration stored by `barkid calibrate`,
or `DEFAULT_THRESHOLD` — and whether a stored calibration fits the GV that scores the queries.

The calibration lives in the settings table: ``threshold`` (a JSON number) and
``threshold_calibration`` (JSON: rates, counts, target, GV α/ρ, descriptor model, time);
docs/decisions/calibration-records.md.
"""

from __future__ import annotations

import json
import logging
import math
from typing import Any

from indexer.serving.defaults import DEFAULT_THRESHOLD, THESIS_GV_ALPHA, THESIS_GV_RHO
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store

log = logging.getLogger(__name__)


def calibration_applies(info: dict[str, Any], *, gv_alpha: int, gv_rho: float, descriptor_model: str) -> bool:
    """Whether the calibration record `info` was made with this GV α, ρ and descriptor model.

    A record without one of them counts as made with the thesis's α = 15, ρ = 0.33 (the only GV
    of the service that wrote such records) and with any model."""
    alpha, rho, model = info.get("gv_alpha"), info.get("gv_rho"), info.get("descriptor_model")
    return (int(THESIS_GV_ALPHA if alpha is None else alpha) == gv_alpha
            and math.isclose(float(THESIS_GV_RHO if rho is None else rho), gv_rho)
            and (model is None or model == descriptor_model))


def save_threshold(store: Store, threshold: float, info: dict[str, Any]) -> None:
    """Store a calibrated threshold and its record (one transaction)."""
    with store.session() as session:
        store.set_setting(SETTING_THRESHOLD, json.dumps(threshold), session)
        store.set_setting(SETTING_THRESHOLD_INFO, json.dumps(info), session)


class ThresholdLookup:
    """The threshold one identifier applies, read from the store on each query (one read of the
    calibration record per lookup), with one warning when the stored calibration does not fit."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._warned = False

    def current(self, *, override: float | None, gv_alpha: int, gv_rho: float,
                descriptor_model: str) -> tuple[float, str]:
        """(threshold, source): `override` ("setting"), else the calibrated one ("calibrated"),
        else DEFAULT_THRESHOLD ("default").

        A GV score counts different things under other GV settings or another descriptor model,
        so a calibration made for others is not used (`calibration_applies`)."""
        if override is not None:
            return float(override), "setting"
        stored = self.store.get_setting(SETTING_THRESHOLD)
        if stored is None:
            return DEFAULT_THRESHOLD, "default"
        info = self.store.get_json_setting(SETTING_THRESHOLD_INFO) or {}
        if not calibration_applies(info, gv_alpha=gv_alpha, gv_rho=gv_rho, descriptor_model=descriptor_model):
            if not self._warned:
                log.warning("the stored threshold was calibrated for other GV settings or another model "
                            "(%s); using the default %g until `barkid calibrate` runs again",
                            info, DEFAULT_THRESHOLD)
                self._warned = True
            return DEFAULT_THRESHOLD, "default"
        try:
            return float(json.loads(stored)), "calibrated"
        except (ValueError, TypeError):
            return DEFAULT_THRESHOLD, "default"
