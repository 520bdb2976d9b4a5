"""The onboard policy runtime: an exported ONNX policy run by onnxruntime on one thread, and `load_policy`,
the one way every command turns a policy argument into something that flies.

The file's metadata must carry an observation and an action spec this stack knows; a policy whose spec
does not match what the caller builds is refused with an error saying what differs, never flown.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from .action import ActionSpec, ActionSpecError
from .baseline import FLOCKING_VARIANTS, FlockingBaseline
from .config import ConfigError
from .observation import ObservationSpec, ObservationSpecError
from .zones import ZoneRadii

POLICY_FORMAT = "swarm-policy-onnx-v1"
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "policies" / "swarm-v3" / "swarm-v3.onnx"
"""The trained policy this release flies by default (shipped with its model card)."""


POLICY_CHOICES = (
    f"one of {sorted(FLOCKING_VARIANTS)} (classical flocking; 'chain' is the imitation teacher) "
    "or the path of an exported .onnx policy"
)
"""What a policy argument accepts, in the words every error and help text uses."""


class PolicyFileError(ValueError):
    """An ONNX policy file that cannot be flown: unreadable, foreign, or built for another spec."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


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
            raise PolicyFileError(self.path, f"not a loadable ONNX model ({exc})") from exc
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        if self.metadata.get("format") != POLICY_FORMAT:
            raise PolicyFileError(self.path, f"metadata 'format' is {self.metadata.get('format')!r}, "
                                             f"not {POLICY_FORMAT!r}: not a swarm policy of this stack")  # fmt: skip
        try:
            self.obs_spec = ObservationSpec.from_metadata(self.metadata)
            self.action_spec = ActionSpec.from_metadata(self.metadata)
        except (ObservationSpecError, ActionSpecError) as exc:
            raise PolicyFileError(self.path, str(exc)) from exc
        if expected_obs is not None and expected_obs.spec_id != self.obs_spec.spec_id:
            raise PolicyFileError(self.path, f"built for observation spec {self.obs_spec.spec_id}, "
                                             f"this drone builds {expected_obs.spec_id}")  # fmt: skip
        if expected_action is not None and expected_action.spec_id != self.action_spec.spec_id:
            raise PolicyFileError(self.path, f"built for action spec {self.action_spec.spec_id}, "
                                             f"this drone maps {expected_action.spec_id}")  # fmt: skip
        self.input_name = self.session.get_inputs()[0].name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """(M, size) observations -> (M, dims) actions in [-1, 1]."""
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_spec.size:
            raise ValueError(f"observations must have shape (M, {self.obs_spec.size}), got {obs.shape}")
        return self.session.run(None, {self.input_name: obs})[0]


def resolve_policy(policy: str | Path, argument: str = "--policy") -> str:
    """The policy a command was given, checked before anything is built: a name of FLOCKING_VARIANTS as it
    is, a file as its absolute path (which stays valid in another working directory). A name wins over a
    file of the same name in the working directory."""
    text = str(policy)
    if text in FLOCKING_VARIANTS:
        return text
    path = Path(text)
    if path.is_file():
        return str(path.resolve())
    found = "a directory" if path.is_dir() else "neither a policy name nor an existing file"
    raise ConfigError(argument, text, f"{found}; expected {POLICY_CHOICES}")


def check_policy(policy: str | Path, argument: str = "--policy") -> str:
    """`resolve_policy`, and a file opened as the runtime would open it (readable, this stack's format, specs
    it knows), so that a command refuses a bad file before it starts anything. Whether the file's specs fit
    the drones it will fly is `load_policy`'s check, once those are known."""
    resolved = resolve_policy(policy, argument)
    if resolved not in FLOCKING_VARIANTS:
        _open_onnx(resolved, policy, argument)
    return resolved


def load_policy(
    policy: str | Path,
    obs_spec: ObservationSpec,
    action_spec: ActionSpec,
    zones: ZoneRadii,
    *,
    argument: str = "--policy",
) -> Callable[[np.ndarray], np.ndarray]:
    """A policy from its name or file, for a drone that builds `obs_spec` and maps `action_spec`: a flocking
    variant (FLOCKING_VARIANTS, its spacing from `zones`) or an exported ONNX file the runtime accepts.

    Every refusal is one ConfigError naming `argument` (the command-line flag or config key the policy
    came from) and what was given: an unknown name or a missing file says what is accepted, a file the
    runtime refuses says why."""
    resolved = resolve_policy(policy, argument)
    if resolved in FLOCKING_VARIANTS:
        return FlockingBaseline.from_zones(obs_spec, action_spec, zones, FLOCKING_VARIANTS[resolved])
    return _open_onnx(resolved, policy, argument, obs_spec, action_spec)


def _open_onnx(
    path: str,
    given: str | Path,
    argument: str,
    obs_spec: ObservationSpec | None = None,
    action_spec: ActionSpec | None = None,
) -> OnnxPolicy:
    try:
        return OnnxPolicy(path, obs_spec, action_spec)
    except PolicyFileError as exc:
        raise ConfigError(argument, str(given), f"policy refused: {exc.reason}") from exc
