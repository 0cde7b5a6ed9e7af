"""Campaign specs: the grid (scenarios x controllers x noise x seeds) and its run options.

Spec (TOML; the built-in ``paper`` is ``robq_sim/campaign/specs/paper.toml``)::

    name = "mine"                          # optional (default: the file's stem)
    scenarios = ["paper-example1", "my.toml"]   # built-in names or paths (relative to the spec)
    controllers = ["robust", "ofrmpc", "ce"]
    noise = ["uniform", "adversarial"]
    seeds = 100                            # a count (seeds 0..99) or a list [3, 7, 11]
    backend = "fast"                       # optional: robust controller's backend
    solver = "clarabel"                    # optional: CVXPY solver
    steps = 30                             # optional: override every scenario's N
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from robq_sim.errors import ConfigError
from robq_sim.solvers import SOLVERS

__all__ = ["MAX_RUNS", "CampaignSpec", "Key", "builtin_specs", "load_spec", "parse_spec", "scenario_label"]

#: One run of the grid: (scenario, controller, noise, seed).
Key = tuple[str, str, str, int]

#: The largest grid (and seed count): the grid's keys and the results are held in memory
#: (about 200 bytes a run), and a million runs is days of compute on a few cores.
MAX_RUNS = 1_000_000
#: Seeds are stored as int64.
MAX_SEED = 2**63 - 1

_SPEC_KEYS = {"name", "scenarios", "controllers", "noise", "seeds", "backend", "solver", "steps"}


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign: the grid and the run options shared by every run.

    Attributes
    ----------
    name : str
        The campaign's name (a stored run belongs to it).
    scenarios : tuple of str
        Built-in scenario names or absolute paths of scenario files.
    controllers : tuple of str
        Registered controller names.
    noise : tuple of str
        Noise models.
    seeds : tuple of int
        The seeds.
    backend : str
        The robust law's backend (default ``"fast"``).
    solver : str
        The CVXPY solver (default ``"clarabel"``).
    steps : int or None
        The number of steps of every run (None: each scenario's own N).
    source : str
        Where the spec came from.
    """

    name: str
    scenarios: tuple[str, ...]
    controllers: tuple[str, ...]
    noise: tuple[str, ...]
    seeds: tuple[int, ...]
    backend: str = "fast"
    solver: str = "clarabel"
    steps: int | None = None
    source: str = ""

    def keys(self) -> list[Key]:
        """Every (scenario, controller, noise, seed) of the grid, in grid order.

        Returns
        -------
        list of tuple
            The run keys.
        """
        return [(s, c, n, int(k)) for s in self.scenarios for c in self.controllers
                for n in self.noise for k in self.seeds]

    @property
    def n_runs(self) -> int:
        """The number of runs of the grid."""
        return len(self.scenarios) * len(self.controllers) * len(self.noise) * len(self.seeds)


def _specs_dir() -> Traversable:
    """The directory of the built-in specs (package data)."""
    return resources.files("robq_sim.campaign") / "specs"


def builtin_specs() -> list[str]:
    """Names of the campaign specs shipped in the package (``paper``)."""
    return sorted(p.name[:-5] for p in _specs_dir().iterdir() if p.name.endswith(".toml"))


def load_spec(path_or_name: str | Path | CampaignSpec) -> CampaignSpec:
    """A campaign spec by built-in name or TOML path, validated.

    Parameters
    ----------
    path_or_name : str, pathlib.Path or CampaignSpec
        A built-in name (``"paper"``), a spec file (needs ``scenarios``, ``controllers``,
        ``noise`` lists and ``seeds``, a count or a list), or a spec (returned as is).

    Returns
    -------
    CampaignSpec
        The validated spec.

    Raises
    ------
    ConfigError
        For an unknown name, a file that is not valid TOML, or a bad key or value (naming it).
    """
    if isinstance(path_or_name, CampaignSpec):
        return path_or_name
    key = str(path_or_name)
    base: Path | None
    if key in builtin_specs():
        text = (_specs_dir() / f"{key}.toml").read_text()
        source, base, stem = f"builtin:{key}", None, key
    else:
        path = Path(key)
        if not path.is_file():
            raise ConfigError(
                f"campaign spec: expected a built-in name {builtin_specs()} or a TOML file, "
                f"found {key!r}"
            )
        from robq_sim.scenarios import read_toml_text

        text = read_toml_text(path, "campaign spec")
        source, base, stem = str(path), path.resolve().parent, path.stem
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign spec {key!r}: not valid TOML: {exc}") from exc
    return parse_spec(doc, source=source, base_dir=base, default_name=stem)



def _str_list(where: str, value: Any, allowed: Sequence[str] | None = None) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: expected a non-empty list of strings, found {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"{where}: expected distinct entries, found duplicates in {value!r}")
    if allowed is not None:
        for v in value:
            if v not in allowed:
                raise ConfigError(f"{where}: expected entries from {list(allowed)}, found {v!r}")
    return tuple(value)


def parse_spec(doc: Mapping[str, Any], *, source: str = "<dict>", base_dir: Path | None = None,
               default_name: str = "campaign") -> CampaignSpec:
    """Validate a parsed spec document (errors name the key, what was expected and found)."""
    from robq_sim.control import BACKENDS, CONTROLLERS
    from robq_sim.noise import NOISE_MODELS

    unknown = sorted(set(doc) - _SPEC_KEYS)
    if unknown:
        raise ConfigError(f"campaign spec: unknown key(s) {unknown}; expected some of "
                          f"{sorted(_SPEC_KEYS)}")
    for req in ("scenarios", "controllers", "noise", "seeds"):
        if req not in doc:
            raise ConfigError(f"campaign spec: {req}: missing (required)")
    name = doc.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"name: expected a non-empty string, found {name!r}")
    scenarios = _spec_scenarios(doc["scenarios"], base_dir)
    controllers = _str_list("controllers", doc["controllers"], sorted(CONTROLLERS))
    noise = _str_list("noise", doc["noise"], NOISE_MODELS)
    seeds = _spec_seeds(doc["seeds"])
    backend = doc.get("backend", "fast")
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {list(BACKENDS)}, found {backend!r}")
    solver = doc.get("solver", "clarabel")
    if solver not in SOLVERS:
        raise ConfigError(f"solver: expected one of {list(SOLVERS)}, found {solver!r}")
    steps = doc.get("steps")
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        raise ConfigError(f"steps: expected a whole number >= 1, found {steps!r}")
    n_runs = len(scenarios) * len(controllers) * len(noise) * len(seeds)
    if n_runs > MAX_RUNS:
        raise ConfigError(
            f"campaign spec: expected at most {MAX_RUNS} runs, found {n_runs} = {len(scenarios)} "
            f"scenarios x {len(controllers)} controllers x {len(noise)} noise x {len(seeds)} seeds")
    return CampaignSpec(name=name, scenarios=tuple(scenarios), controllers=controllers,
                        noise=noise, seeds=seeds, backend=backend, solver=solver, steps=steps,
                        source=source)


def _spec_scenarios(value: Any, base_dir: Path | None) -> list[str]:
    """The ``scenarios`` list checked: built-in names as given, files (relative to
    ``base_dir``) loaded once and kept as resolved paths, no two the same."""
    from robq_sim.scenarios import builtin_scenarios, load_scenario

    raw_sc = _str_list("scenarios", value)
    builtins = builtin_scenarios()
    scenarios: list[str] = []
    for i, s in enumerate(raw_sc):
        if s in builtins:
            scenarios.append(s)
            continue
        p = Path(s)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        if not p.is_file():
            raise ConfigError(f"scenarios[{i}]: expected a built-in name {builtins} or a TOML "
                              f"file, found {s!r}")
        try:
            load_scenario(p)
        except ConfigError as exc:
            raise ConfigError(f"scenarios[{i}] ({s}): {exc}") from exc
        scenarios.append(str(p.resolve()))
    if len(set(scenarios)) != len(scenarios):
        raise ConfigError(f"scenarios: expected distinct entries, found duplicates in {raw_sc!r}")
    return scenarios


def _spec_seeds(seeds_raw: Any) -> tuple[int, ...]:
    """The ``seeds`` entry checked: a count (range(count)) or a list of distinct int64 seeds."""
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool):
        if not 1 <= seeds_raw <= MAX_RUNS:
            raise ConfigError(f"seeds: expected a count from 1 to {MAX_RUNS} (or a list of seeds), "
                              f"found {seeds_raw!r}")
        return tuple(range(seeds_raw))
    if (isinstance(seeds_raw, list) and seeds_raw
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in seeds_raw)):
        if len(seeds_raw) > MAX_RUNS:
            raise ConfigError(f"seeds: expected at most {MAX_RUNS} seeds, found {len(seeds_raw)}")
        for i, v in enumerate(seeds_raw):
            if v > MAX_SEED:
                raise ConfigError(f"seeds[{i}]: expected a seed <= 2**63 - 1 (stored as int64), "
                                  f"found {v}")
        if len(set(seeds_raw)) != len(seeds_raw):
            raise ConfigError(f"seeds: expected distinct seeds, found duplicates in {seeds_raw!r}")
        return tuple(seeds_raw)
    raise ConfigError(
        f"seeds: expected a count >= 1 or a non-empty list of whole numbers >= 0, "
        f"found {seeds_raw!r}"
    )



def scenario_label(scenario: str) -> str:
    """A short name for a scenario key (paths by their stem)."""
    return Path(scenario).stem if ("/" in scenario or scenario.endswith(".toml")) else scenario
