"""The inference node's serving model: load + check + warm, the atomic swap, refused reloads, ``~/reload``.

A new model is built off the hot path (:class:`~biview_touch_ros.ros.worker.ModelLoader` thread, or
in configure) and swapped in by one reference assignment under a lock; a model that fails to load
or does not fit is refused, the old one keeps serving and the reload parameters return to the
values of the serving model (:meth:`ModelSlot.on_loaded`).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.ros import params as P
from biview_touch_ros.ros.messages import joint_state_names
from biview_touch_ros.ros.worker import LoadRequest, ModelLoader

if TYPE_CHECKING:
    from biview_touch_ros.ros.inference_node import InferenceNode

#: parameters whose change loads the model again
RELOAD_KEYS = ("model_path", "device", "dtype", "runtime")
_torch_threads_set = False


def set_torch_threads_once(n: int) -> None:
    """``torch.set_num_threads(n)`` the first time it is called in this process (n = 0: leave torch's default)."""
    global _torch_threads_set
    if _torch_threads_set:
        return
    import torch

    if n > 0:
        torch.set_num_threads(n)
    _torch_threads_set = True


class ModelSlot:
    """The model ``node`` serves and its reloads (see the module docstring).

    Attributes:
        loader: the loader thread (between configure and cleanup), else None.
        last_reload: what the last (re)load did, for ``/diagnostics``.
        reload_failed: whether the last reload was refused.
        suppress_reload: set while the parameters return to the serving model's (no reload then).
    """

    def __init__(self, node: InferenceNode) -> None:
        self._node = node
        self._lock = threading.Lock()
        self.predictor: Any = None
        self.names: list[str] = []
        self.loader: ModelLoader | None = None
        self.serving_request: dict[str, str] = {}
        self.last_reload = ""
        self.reload_failed = False
        self.suppress_reload = False

    def current(self) -> tuple[Any, list[str]]:
        """``(predictor or None, its JointState names)``, consistent with each other."""
        with self._lock:
            return self.predictor, self.names

    @property
    def model_id(self) -> str | None:
        """Id of the model serving now, None before configure."""
        pred = self.predictor
        return None if pred is None else str(pred.model_id)

    def build(self, req: LoadRequest) -> Any:
        """Load + check + warm a Predictor (runs on the loader thread, or in configure)."""
        from biview_touch_ros.serving.inference import Predictor

        node = self._node
        cfg = node.p.settings
        layout = node._layout or HandLayout.default()
        pred = Predictor.from_checkpoint(req.path or None, device=req.device, dtype=req.dtype, layout=layout,
                                         runtime=cfg.runtime, cache_dir=cfg.runtime_cache_dir or None)
        node.get_logger().info(f"inference runtime: {pred.runtime_summary()}")
        if pred.window != cfg.window:
            raise ValueError(
                f"checkpoint {req.path or '(shipped)'} has window T={pred.window} frames but the node runs "
                f"window={cfg.window}; set the 'window' parameter to {pred.window} (restart) or use a matching model"
            )
        pred.warmup(cfg.inference.warmup_iterations)
        return pred

    def install(self, pred: Any, req: LoadRequest) -> None:
        """Serve ``pred`` from now on (the atomic swap the worker sees)."""
        from biview_touch_ros.serving.inference import prediction_names

        names = joint_state_names(prediction_names(pred.horizons_ms))
        with self._lock:
            self.predictor, self.names = pred, names
            self.serving_request = {"model_path": req.path, "device": req.device, "dtype": req.dtype,
                                    "runtime": pred.requested_runtime}

    def clear(self) -> None:
        """Serve nothing (cleanup)."""
        with self._lock:
            self.predictor, self.names = None, []

    def start_loader(self) -> None:
        """The loader thread (configure)."""
        self.loader = ModelLoader(self.build, self.on_loaded)

    def on_loaded(self, req: LoadRequest, pred: Any | None, error: str | None) -> None:
        """Loader-thread callback: swap in the new model, or refuse it and restore the parameters."""
        logger = self._node.get_logger()
        what = req.path or "the shipped model"
        if pred is not None:
            self.install(pred, req)
            self.last_reload, self.reload_failed = f"loaded {pred.model_id} ({req.device}, {req.dtype})", False
            logger.info(f"model swapped: now serving {pred.model_id} ({req.device}, {req.dtype})")
            return
        self.last_reload, self.reload_failed = f"refused {what}: {error}", True
        logger.error(f"new model {what} refused, still serving {self.model_id}: {error}")
        values = self._node.p
        changed = [Parameter(k, value=v) for k, v in self.serving_request.items() if values.get(k) != v]
        if changed:
            self.suppress_reload = True
            try:
                self._node.set_parameters(changed)
            finally:
                self.suppress_reload = False

    def request_reload(self) -> LoadRequest | None:
        """Load the model of the current parameters on the loader thread; None when not configured."""
        if self.loader is None:
            return None
        cfg = self._node.p.settings
        return self.loader.request(cfg.model_path, cfg.device, cfg.dtype)

    def on_reload_srv(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """``~/reload``: answers at once; success = the load was started."""
        reason = P.check_value(self._node.param_spec("model_path"), self._node.p.settings.model_path)
        if reason:
            response.success, response.message = False, f"refused: {reason}"
            return response
        req = self.request_reload()
        if req is None:
            response.success, response.message = False, "node is not configured"
            return response
        response.success = True
        response.message = (f"loading {req.path or 'the shipped model'} (request {req.token}); the old model serves "
                            "until it is swapped in; outcome in the log and /diagnostics (last_reload)")
        return response

    def stop(self) -> None:
        """Stop the loader thread."""
        if self.loader is not None:
            self.loader.stop()
        self.loader = None
