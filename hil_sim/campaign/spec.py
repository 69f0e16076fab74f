"""A campaign's specification: a TOML file → the list of runs, each one ``edge run APP --sim`` command.

A spec has a ``name``, default ``seeds`` and ``duration_s``, and one or more ``[[group]]`` tables;
each group expands to the grid ``apps × params × faults × seeds`` (or ``sample`` runs drawn from it
without replacement, seeded ``sample_seed``)::

    name = "smoke"
    seeds = [1, 2]
    duration_s = 3.0

    [[group]]
    apps = ["van", "ev-brake"]
    faults = ["can_frame_loss"]      # kinds (those an app's rig has no device for are skipped), or "all"
    onsets_s = [1.0, 2.0]
    durations_s = [0.5]
    magnitudes = { can_delay = [0.05] }   # per kind; default 1 (see DEFAULT_MAGNITUDES)
    no_fault = true                  # also the runs without a fault
    [group.params]                   # edge run APP options, name → values (one axis each)
    manoeuvre = ["sine_sweep_40kmh_mu0.85"]

``params`` are the app's own ``edge run`` options by their long names (``manoeuvre``, ``scenario``,
``cycle-seed``, ``speed-kmh``, ``estimator``, ``scene``, ``mass-kg``, ``theta0-deg``…), so a run's
reproducing command is its argv verbatim. A group's ``duration_s`` overrides the campaign's; without
either a run lasts its scenario's own length (the length its app's error figures were measured over).

Vehicle families (``hil_sim.scenarios.vehicle_family``) are the van and hybrid rigs' ``vehicle`` option
(``VAN``, a held-out vehicle's name or ``family:SEED``): a params axis like any other
(``campaigns/vehicles.toml``).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from edge.errors import EdgeValueError, import_optional
from hil_sim.faults import DEVICE_OF_KIND, FAULT_KINDS

#: The devices each app's rig has fault injection on (the balancer's IMU only with an IMU estimator).
APP_DEVICES = {"van": ("can",), "ev-brake": ("can",), "hybrid": ("can",), "tyre-load": ("can",), "traction": ("can",),
               "balancer": ("camera",)}
#: A kind's magnitude when a group gives none (the unit :mod:`hil_sim.faults`' table gives it).
DEFAULT_MAGNITUDES = {"can_frame_loss": 1.0, "can_delay": 0.05, "noise_burst": 5.0, "bias_drift": 0.05,
                      "i2c_error_rate": 0.3}


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault: ``kind`` from :data:`~hil_sim.faults.FAULT_KINDS`, its window and magnitude."""

    kind: str
    onset_s: float
    duration_s: float
    magnitude: float

    @property
    def end_s(self) -> float:
        return self.onset_s + self.duration_s

    def option(self) -> str:
        return f"{self.kind}:{self.onset_s:g}:{self.duration_s:g}:{self.magnitude:g}"


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: ``app`` (an ``edge run`` app), ``params`` (option → value, sorted),
    ``fault`` (or None), ``seed`` and ``duration_s`` (simulated seconds; None: the scenario's own)."""

    app: str
    params: tuple[tuple[str, Any], ...]
    fault: FaultSpec | None
    seed: int
    duration_s: float | None

    def argv(self) -> list[str]:
        """The ``edge run`` arguments of this run (after ``edge run``)."""
        args = [self.app, "--sim"] + ([] if self.duration_s is None else ["--duration", f"{self.duration_s:g}"])
        args += ["--seed", str(self.seed)]
        for name, value in self.params:
            args += [f"--{name}", str(value)]
        if self.fault is not None:
            args += ["--fault", self.fault.option()]
        return args

    def command(self) -> str:
        """The one command that reruns this run alone."""
        return "edge run " + shlex.join(self.argv())

    @property
    def run_id(self) -> str:
        """A stable name of the run: its command's hash (a rerun of the campaign finds it again)."""
        return hashlib.sha1(self.command().encode()).hexdigest()[:16]

    @property
    def params_text(self) -> str:
        return json.dumps(dict(self.params), sort_keys=True)


def app_devices(app: str, params: dict[str, Any]) -> tuple[str, ...]:
    """The fault devices ``app``'s rig has with these options (the balancer's IMU with ``estimator`` imu/fusion)."""
    if app not in APP_DEVICES:
        raise EdgeValueError(f"campaign: unknown app {app!r}; the apps are {', '.join(APP_DEVICES)}")
    devices = APP_DEVICES[app]
    if app == "balancer" and params.get("estimator", "camera") in ("imu", "fusion"):
        devices = ("imu",) + (() if params["estimator"] == "imu" else devices)
    return devices


def _kinds(wanted: Any, devices: tuple[str, ...]) -> list[str]:
    applicable = [k for k in FAULT_KINDS if DEVICE_OF_KIND[k] in devices]
    if wanted == "all":
        return applicable
    unknown = [k for k in wanted if k not in FAULT_KINDS]
    if unknown:
        raise EdgeValueError(f"campaign: unknown fault kinds {unknown}; the kinds are {', '.join(FAULT_KINDS)}")
    return [k for k in wanted if k in applicable]


def _faults(group: dict[str, Any], devices: tuple[str, ...]) -> list[FaultSpec | None]:
    faults: list[FaultSpec | None] = [None] if group.get("no_fault", False) else []
    magnitudes = group.get("magnitudes", {})
    for kind in _kinds(group.get("faults", []), devices):
        for onset, duration, magnitude in itertools.product(
                group.get("onsets_s", [1.0]), group.get("durations_s", [0.5]),
                magnitudes.get(kind, [DEFAULT_MAGNITUDES.get(kind, 1.0)])):
            faults.append(FaultSpec(kind, float(onset), float(duration), float(magnitude)))
    return faults


def expand_group(group: dict[str, Any], seeds: Iterable[int], duration_s: float | None) -> list[RunSpec]:
    """One ``[[group]]``'s runs (see the module docstring)."""
    params = group.get("params", {})
    duration_s = group.get("duration_s", duration_s)
    duration_s = None if duration_s is None else float(duration_s)
    names = sorted(params)
    runs = []
    for app in group["apps"]:
        for values in itertools.product(*(params[n] if isinstance(params[n], list) else [params[n]] for n in names)):
            chosen = dict(zip(names, values, strict=True))
            for fault in _faults(group, app_devices(app, chosen)):
                for seed in group.get("seeds", seeds):
                    runs.append(RunSpec(app, tuple(sorted(chosen.items())), fault, int(seed), duration_s))
    if "sample" in group and int(group["sample"]) < len(runs):
        rng = np.random.default_rng(int(group.get("sample_seed", 0)))
        runs = [runs[i] for i in sorted(rng.choice(len(runs), int(group["sample"]), replace=False))]
    return runs


@dataclass(frozen=True)
class Campaign:
    """A loaded spec: its ``name`` and its ``runs`` (duplicates removed, first kept)."""

    name: str
    runs: tuple[RunSpec, ...]


def load_campaign(path: str | Path) -> Campaign:
    """Read a campaign TOML (see the module docstring) into its runs."""
    path = Path(path)
    try:
        import tomllib
    except ModuleNotFoundError:   # Python 3.10: the same parser, as the campaign extra's tomli
        tomllib = import_optional("tomli", "campaign specs on Python 3.10", "campaign")
    try:
        spec = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise EdgeValueError(f"campaign: expected a readable TOML spec at {path}, got {type(exc).__name__}: {exc}; "
                             "see hil_sim.campaign.spec for the format") from None
    groups = spec.get("group", [])
    if not groups or not all("apps" in g for g in groups):
        raise EdgeValueError(f"campaign {path}: expected one or more [[group]] tables each with apps = [...], got "
                             f"{len(groups)} group(s); see hil_sim.campaign.spec")
    runs: dict[str, RunSpec] = {}
    for group in groups:
        for run in expand_group(group, spec.get("seeds", [0]), spec.get("duration_s")):
            runs.setdefault(run.run_id, run)
    return Campaign(str(spec.get("name", path.stem)), tuple(runs.values()))
