"""The method mini-language of `gpskit compare`: which algorithms, with how many samples and which
settings, and the sweeps over their settings.

A *method* is an algorithm with a number of samples per iteration and optional settings, written
``ALGO[@SAMPLES][:FIELD=VALUE[:FIELD=VALUE...]]`` (``reps@100``, ``lqr-flm:prior=none``). An
algorithm given without ``@SAMPLES`` expands to the paper's settings (:data:`PAPER_SAMPLES`:
LQR-FLM 5 with the GMM prior and 20 without, PILCO 5, REPS/RWR/CEM 20 and 100, REPS with synthetic
samples 20, iLQG 1). A sweep is ``SECTION.FIELD=V1,V2,...`` (``reps.epsilon=0.5,1,2``); counts
(``--seeds``, ``--budget``, ...) are ``N`` for every method or ``ALGO=N`` for one algorithm's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import typing
from dataclasses import dataclass

from gpskit.algorithms import ALGORITHMS
from gpskit.experiment.config import RunConfig, flat_hints, from_dict

#: Samples per iteration of each algorithm in the paper's comparison (None: the algorithm's default).
PAPER_SAMPLES: dict[str, tuple[int | None, ...]] = {"lqr-flm": (None,), "reps": (20, 100), "rwr": (20, 100),
                                                    "cem": (20, 100), "reps-synthetic": (20,), "pilco": (5,),
                                                    "ilqg": (1,)}
#: The methods compared when --algos is not given.
DEFAULT_ALGOS = "lqr-flm,lqr-flm:prior=none,reps,reps-synthetic,rwr,cem,pilco,ilqg"


class CompareError(ValueError):
    """Bad input to `gpskit compare` (reported in one line, exit status 2)."""


def section_class(section: str):
    hints = typing.get_type_hints(RunConfig)
    if section not in hints or not dataclasses.is_dataclass(hints[section]):
        raise CompareError(f"{section}: not an algorithm's settings section of the run config")
    return hints[section]


def parse_value(where: str, cls, name: str, text: str):
    """Parse ``text`` as the type of field ``name`` of config dataclass ``cls``."""
    fields = flat_hints(cls)
    if name not in fields:
        raise CompareError(f"{where}: {cls.__name__} has no field {name!r}; fields: {', '.join(sorted(fields))}")
    hint = fields[name]
    text = text.strip()
    if typing.get_origin(hint) is typing.Literal:
        allowed = typing.get_args(hint)
        if text not in allowed:
            raise CompareError(f"{where}: {text!r} is not one of {', '.join(map(repr, allowed))}")
        return text
    if hint is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise CompareError(f"{where}: {text!r} is not a boolean (true/false)")
    if hint in (int, float):
        with contextlib.suppress(ValueError):
            return hint(text)
        with contextlib.suppress(ValueError):
            if hint is int and float(text).is_integer():     # 1e3, 100.0
                return int(float(text))
        raise CompareError(f"{where}: {text!r} is not {'an integer' if hint is int else 'a number'}")
    return text


@dataclass(frozen=True)
class Method:
    """One line of the comparison: an algorithm, its samples per iteration and settings."""

    algo: str
    samples: int
    overrides: tuple[tuple[str, object], ...] = ()

    @property
    def label(self) -> str:
        opts = "".join(f":{k}={v}" for k, v in self.overrides)
        return f"{self.algo}{opts}@{self.samples}"

    @property
    def slug(self) -> str:
        return self.label.replace(":", "_").replace("=", "-").replace("/", "-").replace(" ", "-")

    @property
    def section(self) -> str:
        return ALGORITHMS[self.algo].config_field

    def with_overrides(self, extra: dict) -> "Method":
        return Method(self.algo, self.samples, tuple(sorted({**dict(self.overrides), **extra}.items())))


def parse_methods(spec: str) -> list[Method]:
    """``ALGO[@N][:FIELD=VALUE...]`` entries separated by commas (an empty entry is refused)."""
    out: list[Method] = []
    for item in (spec.split(",") if (spec or "").strip() else []):
        item = item.strip()
        if not item:
            raise CompareError(f"--algos {spec}: an empty entry (two commas in a row, or one at an end)")
        head, _, rest = item.partition(":")
        samples_txt = None
        if "@" in rest:
            rest, _, samples_txt = rest.rpartition("@")
        if "@" in head:
            head, _, samples_txt = head.partition("@")
        name = head.strip()
        if name not in ALGORITHMS:
            raise CompareError(f"--algos: unknown algorithm {name!r}; allowed: {', '.join(sorted(ALGORITHMS))}")
        cls = section_class(ALGORITHMS[name].config_field)
        overrides = {}
        for kv in filter(None, rest.split(":")):
            if "=" not in kv:
                raise CompareError(f"--algos {item}: expected FIELD=VALUE after ':', got {kv!r}")
            k, v = kv.split("=", 1)
            k = k.strip().replace("-", "_")
            overrides[k] = parse_value(f"--algos {item}", cls, k, v)
        ov = tuple(sorted(overrides.items()))
        if samples_txt is not None:
            try:
                counts = (int(samples_txt),)
            except ValueError:
                raise CompareError(f"--algos {item}: samples after '@' must be an integer, got {samples_txt!r}") from None
            if counts[0] < 1:
                raise CompareError(f"--algos {item}: samples after '@' must be >= 1, got {counts[0]}")
        else:
            counts = PAPER_SAMPLES.get(name, (None,))
        for n in counts:
            if n is None:
                n = ALGORITHMS[name].default_samples(from_dict(cls, dict(ov)))
            m = Method(name, int(n), ov)
            if m not in out:
                out.append(m)
    if not out:
        raise CompareError("--algos: expected at least one algorithm")
    return out


def parse_sweeps(specs: list[str], methods: list[Method]) -> dict[str, list[tuple[str, list]]]:
    """``SECTION.FIELD=V1,V2,...`` -> {section: [(field, values), ...]}."""
    out: dict[str, list[tuple[str, list]]] = {}
    sections = {m.section for m in methods}
    for spec in specs or []:
        if "=" not in spec or "." not in spec.split("=", 1)[0]:
            raise CompareError(f"--sweep {spec}: expected SECTION.FIELD=V1,V2,... (e.g. reps.epsilon=0.5,1,2)")
        key, values = spec.split("=", 1)
        section, name = key.strip().replace("-", "_").split(".", 1)
        cls = section_class(section)
        if section not in sections:
            raise CompareError(f"--sweep {spec}: no method in --algos uses the {section!r} settings")
        vals = [parse_value(f"--sweep {key}", cls, name, v) for v in values.split(",") if v.strip()]
        if not vals:
            raise CompareError(f"--sweep {spec}: expected at least one value")
        out.setdefault(section, []).append((name, vals))
    return out


def parse_counts(option: str, specs: list[str] | None, methods: list[Method] = ()) -> dict:
    """``N`` or ``ALGO=N`` entries (an option given several times) -> {"" or algo: N}, refusing unused ALGOs."""
    out = {}
    for spec in specs or []:
        algo, _, value = str(spec).rpartition("=")
        algo = algo.strip()
        if algo and algo not in ALGORITHMS:
            raise CompareError(f"{option} {spec}: unknown algorithm {algo!r}; allowed: {', '.join(sorted(ALGORITHMS))}")
        if algo and methods and algo not in {m.algo for m in methods}:
            raise CompareError(f"{option} {spec}: no method in --algos uses {algo!r}")
        try:
            n = int(value)
        except ValueError:
            raise CompareError(f"{option} {spec}: expected N or ALGO=N with an integer N") from None
        if n < 1:
            raise CompareError(f"{option}: expected an integer >= 1, got {n}")
        out[algo] = n
    return out
