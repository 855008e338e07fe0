"""The ``dsmnet`` backend: the learned PCR+PCS cycle (dsmnet_ros.model.inference) per window.

The model is loaded once, lazily, on the first window (weights_only=True, on ``device``). The
options (:class:`~dsmnet_ros.model.options.DsmnetOptions`, ``backend.dsmnet.*``) are handed to
the inference as they are: one object, one validation.
"""
from __future__ import annotations

import time

from dsmnet_ros.model.options import DsmnetOptions
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult, register_backend

__all__ = ["DsmnetBackend", "DsmnetOptions"]


@register_backend
class DsmnetBackend(Backend):
    """DSMNet (PCR + PCS cycle) refinement of a window of keyframes."""

    name = "dsmnet"
    options_cls = DsmnetOptions

    def __init__(self, options: DsmnetOptions | None = None) -> None:
        super().__init__(options)
        self._model = None

    def _load(self):
        if self._model is None:
            from dsmnet_ros.model.inference import DSMNetInference

            self._model = DSMNetInference.from_weights(options=self.options)
        return self._model

    @property
    def device(self) -> str:
        return str(self._load().device)

    def refine(self, window: Window) -> WindowResult:
        t0 = time.perf_counter()
        model = self._load()
        t_load = time.perf_counter() - t0
        out = model.refine(window.points_sensor, window.T_world_sensor, n_fixed=window.n_fixed)
        timings = {**out.timings_s, "load": t_load}
        return WindowResult(T_world_sensor=out.T_world_sensor, points_world=out.points_world,
                            confidence=out.confidence, timings_s=timings,
                            info={"maps": out.maps, "iterations": model.iterations, "window": window.index})
