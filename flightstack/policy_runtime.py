"""The onboard policy runtime: an exported ONNX policy run by onnxruntime on one thread.

The file's metadata must carry an observation and an action spec this stack knows; a policy whose spec
does not match what the caller builds is refused with an error saying what differs, never flown.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .action import ActionSpec, ActionSpecError
from .observation import ObservationSpec, ObservationSpecError

POLICY_FORMAT = "swarm-policy-onnx-v1"
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "policies" / "swarm-v3" / "swarm-v3.onnx"
"""The trained policy this release flies by default (issue 4's, shipped with its model card)."""


class PolicyFileError(ValueError):
    """An ONNX policy file that cannot be flown: unreadable, foreign, or built for another spec."""


class OnnxPolicy:
    def __init__(self, path: str | Path, expected_obs: ObservationSpec | None = None,
                 expected_action: ActionSpec | None = None) -> None:  # fmt: skip
        import onnxruntime as ort

        self.path = Path(path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            raise PolicyFileError(f"{self.path}: not a loadable ONNX model ({exc})") from exc
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        if self.metadata.get("format") != POLICY_FORMAT:
            raise PolicyFileError(f"{self.path}: metadata 'format' is {self.metadata.get('format')!r}, "
                                  f"not {POLICY_FORMAT!r}: not a swarm policy of this stack")  # fmt: skip
        try:
            self.obs_spec = ObservationSpec.from_metadata(self.metadata)
            self.action_spec = ActionSpec.from_metadata(self.metadata)
        except (ObservationSpecError, ActionSpecError) as exc:
            raise PolicyFileError(f"{self.path}: {exc}") from exc
        if expected_obs is not None and expected_obs.spec_id != self.obs_spec.spec_id:
            raise PolicyFileError(f"{self.path}: built for observation spec {self.obs_spec.spec_id}, "
                                  f"this drone builds {expected_obs.spec_id}")  # fmt: skip
        if expected_action is not None and expected_action.spec_id != self.action_spec.spec_id:
            raise PolicyFileError(f"{self.path}: built for action spec {self.action_spec.spec_id}, "
                                  f"this drone maps {expected_action.spec_id}")  # fmt: skip
        self.input_name = self.session.get_inputs()[0].name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """(M, size) observations -> (M, dims) actions in [-1, 1]."""
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_spec.size:
            raise ValueError(f"observations must have shape (M, {self.obs_spec.size}), got {obs.shape}")
        return self.session.run(None, {self.input_name: obs})[0]
