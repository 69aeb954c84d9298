"""A Gaussian policy ``pi(u | o) = N(mu_theta(o), Sigma)``, float64: an MLP mean on the normalised
observation with de-normalised output (the normalisation set from training data travels with the
weights) and a full state-independent covariance, which the fit sets in closed form. Saved as
safetensors with a JSON :class:`PolicySpec` in the header, or as numpy arrays; never pickled."""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from gpskit._files import atomic_write_bytes

#: Most mean-network parameters a policy spec may ask for (files are checked before building).
MAX_PARAMETERS = 50_000_000


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors' names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}:{t.dtype}:{list(t.shape)};".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()

POLICY_FORMAT = "gpskit-policy"
POLICY_VERSION = 2  # 2: a checksum of the weights in the metadata (1: none)
ACTIVATIONS = {"softplus": nn.Softplus, "relu": nn.ReLU, "tanh": nn.Tanh}
DTYPE = torch.float64


class PolicyError(ValueError):
    """A policy file or checkpoint that is not a gpskit policy, or does not fit the task."""


@dataclass(frozen=True)
class PolicySpec:
    """Everything needed to rebuild a policy besides its numbers: the observation and action sizes,
    the MLP (0 hidden layers: linear), one name per observation entry (the layout trained on) and
    the task trained on ("" if none)."""

    dO: int
    dU: int
    hidden_layers: int = 1
    hidden_units: int = 40
    activation: str = "softplus"
    obs_names: tuple[str, ...] = field(default=())
    task: str = ""

    def __post_init__(self):
        for name, lo in (("dO", 1), ("dU", 1), ("hidden_layers", 0), ("hidden_units", 1)):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                raise PolicyError(f"{name}: expected an integer >= {lo}, got {v!r}")
        if self.activation not in ACTIVATIONS:
            raise PolicyError(f"activation: expected one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")
        # Bound what a (possibly crafted) file can ask to allocate before anything is built.
        if self.parameter_count() > MAX_PARAMETERS:
            raise PolicyError(f"hidden_units, hidden_layers, dO, dU: a policy of {self.parameter_count():.3g} "
                              f"parameters is beyond the {MAX_PARAMETERS:.0e} gpskit builds")
        names = tuple(str(n) for n in self.obs_names) or tuple(f"o{i}" for i in range(self.dO))
        if len(names) != self.dO:
            raise PolicyError(f"obs_names: expected {self.dO} names, got {len(names)}")
        object.__setattr__(self, "obs_names", names)

    def parameter_count(self) -> int:
        """Weights and biases of the mean network (the normalisation and covariance are smaller)."""
        sizes = [int(self.dO)] + [int(self.hidden_units)] * int(self.hidden_layers) + [int(self.dU)]
        return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)     # obs_names, a tuple, as a JSON list

    @classmethod
    def from_json(cls, text: str) -> "PolicySpec":
        try:
            return cls(**json.loads(text))      # __post_init__ makes obs_names a tuple
        except (json.JSONDecodeError, TypeError) as err:
            raise PolicyError(f"policy spec: not a valid gpskit policy spec ({err})") from None


def check_layout(spec: PolicySpec, obs_names: Sequence[str], task: str | None = None) -> None:
    """Refuse a policy whose observation layout (or task) is not the given one."""
    obs_names = tuple(obs_names)
    if task is not None and spec.task and task != spec.task:
        raise PolicyError(f"the policy was trained on task {spec.task!r}, not {task!r}")
    if obs_names != spec.obs_names:
        if len(obs_names) != len(spec.obs_names):
            detail = f"{len(spec.obs_names)} entries, the task gives {len(obs_names)}"
        else:
            diff = [i for i, (a, b) in enumerate(zip(spec.obs_names, obs_names)) if a != b]
            i = diff[0]
            detail = (f"entry {i} is {spec.obs_names[i]!r} for the policy and {obs_names[i]!r} for the "
                      f"task ({len(diff)} entries differ)")
        raise PolicyError(f"observation layout mismatch: the policy expects {detail}")


class GaussianPolicy(nn.Module):
    """``pi(u|o) = N(mu_theta(o), covar)`` with an MLP mean; ``seed`` fixes the initial weights (without
    touching torch's global generator), ``init_var`` the initial covariance ``init_var * I``."""

    def __init__(self, spec: PolicySpec, seed: int = 0, init_var: float = 1.0):
        super().__init__()
        self.spec = spec
        dO, dU = spec.dO, spec.dU
        layers: list[nn.Module] = []
        gen = torch.Generator().manual_seed(int(seed))
        width = dO
        for _ in range(spec.hidden_layers):
            layers += [nn.Linear(width, spec.hidden_units, dtype=DTYPE), ACTIVATIONS[spec.activation]()]
            width = spec.hidden_units
        layers.append(nn.Linear(width, dU, dtype=DTYPE))
        self.net = nn.Sequential(*layers)
        with torch.no_grad():
            for m in self.net:
                if isinstance(m, nn.Linear):
                    bound = 1.0 / np.sqrt(m.in_features)
                    m.weight.copy_(torch.empty_like(m.weight).uniform_(-bound, bound, generator=gen))
                    m.bias.zero_()
        self.register_buffer("obs_mean", torch.zeros(dO, dtype=DTYPE))
        self.register_buffer("obs_scale", torch.ones(dO, dtype=DTYPE))
        self.register_buffer("act_mean", torch.zeros(dU, dtype=DTYPE))
        self.register_buffer("act_scale", torch.ones(dU, dtype=DTYPE))
        self.register_buffer("covar", float(init_var) * torch.eye(dU, dtype=DTYPE))
        self.register_buffer("normalized", torch.zeros((), dtype=torch.bool))
        self._cache: dict[str, np.ndarray] | None = None

    @property
    def dO(self) -> int:
        return self.spec.dO

    @property
    def dU(self) -> int:
        return self.spec.dU

    @property
    def is_normalized(self) -> bool:
        """Whether the normalisation has been set from data."""
        return bool(self.normalized)

    def _numpy(self) -> dict[str, np.ndarray]:
        if self._cache is None:
            cov = self.covar.detach().numpy().copy()
            chol = np.linalg.cholesky(cov)
            inv = np.linalg.inv(cov)
            self._cache = {"covar": cov, "chol": chol, "inv_covar": 0.5 * (inv + inv.T),
                           "logdet": float(2 * np.log(np.diag(chol)).sum())}
        return self._cache

    def changed(self) -> None:
        """Drop cached numpy copies (call after changing parameters or buffers in place)."""
        self._cache = None

    @property
    def covariance(self) -> np.ndarray:
        """The action covariance, [dU, dU] (a copy)."""
        return self._numpy()["covar"].copy()

    @property
    def chol(self) -> np.ndarray:
        """The covariance's Cholesky factor, [dU, dU] (cached until :meth:`changed`)."""
        return self._numpy()["chol"]

    @property
    def inv_covar(self) -> np.ndarray:
        return self._numpy()["inv_covar"]

    @property
    def logdet_covar(self) -> float:
        return self._numpy()["logdet"]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean action for observations [..., dO] (a tensor); returns [..., dU]."""
        z = (obs - self.obs_mean) / self.obs_scale
        return self.net(z) * self.act_scale + self.act_mean

    def _obs(self, O) -> torch.Tensor:
        O = np.asarray(O, dtype=np.float64)
        if O.shape[-1:] != (self.dO,):
            raise PolicyError(f"observation: expected shape [..., {self.dO}], got {list(O.shape)}")
        return torch.from_numpy(np.ascontiguousarray(O))

    def mean(self, O) -> np.ndarray:
        """Mean actions for observations O [..., dO] (numpy); returns [..., dU]."""
        with torch.no_grad():
            return self(self._obs(O)).numpy()

    def act(self, t: int, o: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Action for observation ``o`` [dO]; ``noise`` is a standard-normal draw of size dU."""
        u = self.mean(o)
        if noise is not None:
            u = u + self.chol @ noise
        return u

    def jacobian(self, O) -> tuple[np.ndarray, np.ndarray]:
        """Mean actions [..., dU] and their Jacobians d mu / d o [..., dU, dO] at O [..., dO]."""
        obs = self._obs(O)
        shape = obs.shape[:-1]
        flat = obs.reshape(-1, self.dO).clone().requires_grad_(True)
        out = self(flat)
        jac = torch.empty(flat.shape[0], self.dU, self.dO, dtype=DTYPE)
        for u in range(self.dU):
            (g,) = torch.autograd.grad(out[:, u].sum(), flat, retain_graph=u < self.dU - 1)
            jac[:, u] = g
        return (out.detach().numpy().reshape(shape + (self.dU,)), jac.numpy().reshape(shape + (self.dU, self.dO)))

    def log_prob(self, O, U) -> np.ndarray:
        """log pi(u|o) for O [..., dO], U [..., dU]; returns [...]."""
        d = np.asarray(U, dtype=np.float64) - self.mean(O)
        maha = np.einsum("...i,ij,...j->...", d, self.inv_covar, d)
        return -0.5 * (maha + self.logdet_covar + self.dU * np.log(2 * np.pi))

    def set_normalization(self, O, U, min_scale: float = 1e-6, preserve: bool = True) -> None:
        """Normalisation from observations O [M, dO] and target actions U [M, dU]: means and standard
        deviations (below ``min_scale``: 1). With ``preserve`` the first and last layers are
        re-parameterised so that the policy computes the same function as before (to rounding)."""
        O = np.asarray(O, dtype=np.float64).reshape(-1, self.dO)
        U = np.asarray(U, dtype=np.float64).reshape(-1, self.dU)

        def scale(A):
            s = A.std(axis=0)
            return np.where(s < min_scale, 1.0, s)

        new = [torch.from_numpy(a) for a in (O.mean(axis=0), scale(O), U.mean(axis=0), scale(U))]
        with torch.no_grad():
            if preserve and self.is_normalized:
                m1, s1, c1, a1 = self.obs_mean.clone(), self.obs_scale.clone(), self.act_mean.clone(), self.act_scale.clone()
                m2, s2, c2, a2 = new
                first, last = self.net[0], self.net[len(self.net) - 1]
                first.bias.add_(first.weight @ ((m2 - m1) / s1))
                first.weight.mul_((s2 / s1)[None, :])
                last.weight.mul_((a1 / a2)[:, None])
                last.bias.copy_((last.bias * a1 + c1 - c2) / a2)
            for buf, val in zip((self.obs_mean, self.obs_scale, self.act_mean, self.act_scale), new):
                buf.copy_(val)
            self.normalized.fill_(True)
        self.changed()

    def set_covariance(self, covar) -> None:
        covar = np.asarray(covar, dtype=np.float64)
        if covar.shape != (self.dU, self.dU):
            raise PolicyError(f"covar: expected shape [{self.dU}, {self.dU}], got {list(covar.shape)}")
        covar = 0.5 * (covar + covar.T)
        if not np.all(np.isfinite(covar)) or np.linalg.eigvalsh(covar)[0] <= 0:
            raise PolicyError("covar: not a finite positive-definite matrix")
        with torch.no_grad():
            self.covar.copy_(torch.from_numpy(covar))
        self.changed()

    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().clone().contiguous() for k, v in self.state_dict().items()}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Weights, normalisation and covariance as numpy arrays, plus ``spec`` (a JSON string)."""
        return {**{k: v.numpy() for k, v in self.tensors().items()}, "spec": np.array(self.spec.to_json())}

    @classmethod
    def from_tensors(cls, spec: PolicySpec, tensors: dict[str, torch.Tensor], where: str) -> "GaussianPolicy":
        policy = cls(spec)
        expected = policy.state_dict()
        missing = sorted(set(expected) - set(tensors))
        extra = sorted(set(tensors) - set(expected))
        if missing or extra:
            raise PolicyError(f"{where}: the tensors do not fit the policy spec (missing {missing}, "
                              f"unexpected {extra})")
        for k, v in expected.items():
            if tuple(tensors[k].shape) != tuple(v.shape):
                raise PolicyError(f"{where}: tensor {k!r} has shape {list(tensors[k].shape)}, the spec "
                                  f"needs {list(v.shape)}")
        policy.load_state_dict({k: tensors[k].to(v.dtype) for k, v in expected.items()})
        policy.changed()
        return policy

    @classmethod
    def from_arrays(cls, arrays: dict) -> "GaussianPolicy":
        """Inverse of :meth:`to_arrays` (e.g. from an ``np.load``-ed checkpoint)."""
        if "spec" not in arrays:
            raise PolicyError("policy arrays: no 'spec' entry; not a gpskit policy")
        spec = PolicySpec.from_json(str(np.asarray(arrays["spec"])))
        tensors = {k: torch.from_numpy(np.array(v)) for k, v in arrays.items() if k != "spec"}
        return cls.from_tensors(spec, tensors, "policy arrays")

    def save(self, path: str | Path) -> Path:
        """Write a safetensors file (atomically: a temporary file renamed over ``path``)."""
        from safetensors.torch import save as st_save

        path = Path(path)
        tensors = self.tensors()
        data = st_save(tensors, metadata={"format": POLICY_FORMAT, "version": str(POLICY_VERSION),
                                          "spec": self.spec.to_json(), "sha256": _digest(tensors)})
        atomic_write_bytes(path, data)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "GaussianPolicy":
        """Read a file written by :meth:`save`; :class:`PolicyError` for anything else."""
        from safetensors import SafetensorError, safe_open

        path = Path(path)
        if not path.is_file():
            raise PolicyError(f"{path}: policy file not found")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                if meta.get("format") != POLICY_FORMAT:
                    raise PolicyError(f"{path}: not a gpskit policy (a safetensors file without "
                                      f"format={POLICY_FORMAT!r} in its metadata)")
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except (SafetensorError, OSError, UnicodeDecodeError) as err:
            raise PolicyError(f"{path}: not a gpskit policy file (unreadable as safetensors: {err})") from None
        if meta.get("version") not in ("1", str(POLICY_VERSION)):
            raise PolicyError(f"{path}: gpskit policy format version {meta.get('version')!r}, this gpskit "
                              f"reads versions 1 and {POLICY_VERSION}")
        if meta.get("version") == "1":
            logging.getLogger(__name__).warning("%s: a version-1 policy file has no checksum; its weights "
                                                "cannot be checked", path)
        elif meta.get("sha256") != _digest(tensors):
            raise PolicyError(f"{path}: the weights do not match the checksum in the file's metadata "
                              "(the file was changed or damaged after it was written)")
        spec = PolicySpec.from_json(meta.get("spec", ""))
        return cls.from_tensors(spec, tensors, str(path))
