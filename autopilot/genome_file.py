"""Genome files (.npz): the flat genome, its network layout, the model version, the tag trigger
(field ``tag_trigger``, written only when not "level", so files from before it existed and
level-trigger files are byte-identical), the controller that reads the genome (field
``controller``, written only when not "feedforward", the paper's network: see
``autopilot.controller``), the experiment it came from, free-form provenance and the scenario
it was evolved in (field ``scenario``, written only when known, so files from before it existed
read as "scenario not recorded": see below).
Written by ``mav-gs genome`` and ``mav-gs evolve``, read by ``mav-gs replay``, ``mav-autopilot``
and the swarm.

Every field is checked on reading, and anything else is refused with a ``GenomeError`` naming
the file and the field (``FIELDS`` lists them with the dtype and shape each must have):

- ``format``, ``experiment``, ``provenance``, ``tag_trigger`` and ``controller`` are 0-d unicode
  strings (``controller`` a built-in name or ``module:Class``);
  ``provenance`` holds a JSON object with finite numbers only;
- ``model_version`` is a 0-d integer equal to this mavswarm's ``MODEL_VERSION``;
- ``layout`` is three integers [7 or 9, hidden >= 1, 2], or with K signal channels
  (``autopilot.signals``, K = 1 .. SIGNALS_MAX) [7 or 9 + K, hidden >= 1, 2 + K];
- ``genome`` is float64 of shape (the controller's genome length for the layout,) with every gene finite. A NaN
  or infinite gene is refused: the network's outputs would be NaN, and a NaN turn flies the MAV
  to NaN positions. Large finite genes are accepted (the sigmoids saturate; bounding them is the
  optimizer's business, not the file's);
- ``fitness`` is a 0-d float64, finite or NaN ("not known": a random genome);
- ``scenario`` is a 0-d unicode string holding a JSON object with finite numbers only: the world
  settings the genome was evolved under (``sitl.settings.WorldSettings.to_record``: map name and
  content digest ``map_sha256``, target, evader speed divisor and clearance, sonar beam,
  cooperative, tag trigger). This file keeps it a plain dict (the autopilot does not import the
  world's rules); ``sitl.scenario_args.scenario_with_genome`` interprets it, and ``mav-gs
  replay`` and ``mav-swarm up`` fly it by default. Only the two keys that are the genome's own
  fields are checked here: ``tag_trigger`` must equal the file's tag trigger and ``cooperative``
  its layout (9 inputs), and ``signals`` the layout's signal channels. Absent (``GenomeFile.scenario`` None): not recorded, a file from before
  scenarios were recorded or a random genome;
- a field this version does not know is refused rather than ignored: it was written by a newer
  mavswarm and may change what the genome means (as ``tag_trigger`` did).

Written fields always have these dtypes, so every file ``save_genome`` wrote reads back.
"""

import errno
import io
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from autopilot.controller import make_controller
from autopilot.network import MODEL_VERSION, TAG_TRIGGERS, Layout
from maps.constants import SIGNALS_MAX
from maps.files import atomic_write_bytes, named_os_error

FORMAT = "mavswarm-genome"
REQUIRED_FIELDS = ("format", "genome", "layout", "model_version")
# field -> what it must be (the error message's words); every field a file may hold.
FIELDS = {
    "format": f"the string {FORMAT!r}",
    "genome": "a 1-D float64 array of finite genes",
    "layout": "three integers [7 or 9 (+ K), hidden >= 1, 2 (+ K)], K signals in 0..2",
    "model_version": "an integer",
    "experiment": "a string",
    "fitness": "a finite float64 scalar or NaN (not known)",
    "provenance": "a string holding a JSON object",
    "tag_trigger": "a string",
    "controller": "a string naming a controller",
    "scenario": "a string holding a JSON object",
}


class GenomeError(ValueError):
    user_facing = True


@dataclass
class GenomeFile:
    genome: np.ndarray  # (genome_length,) float64
    layout: Layout
    model_version: int = MODEL_VERSION
    experiment: str = ""
    fitness: float = float("nan")
    provenance: dict = field(default_factory=dict)
    tag_trigger: str = "level"  # autopilot.network.TAG_TRIGGERS: how the network's tag output fires
    controller: str = "feedforward"  # autopilot.controller: the controller that reads the genome
    # The world settings it was evolved under, as JSON (sitl.settings.WorldSettings.to_record);
    # None: not recorded (an older file, or a random genome).
    scenario: dict | None = None

    @property
    def cooperative(self) -> bool:
        return self.layout.n_in - self.signals == 9

    @property
    def signals(self) -> int:
        """Signal channels of its controller (outputs beyond steering and tag)."""
        return self.layout.n_out - 2

    def make_controller(self):
        """The ``autopilot.controller.Controller`` of this genome (its name and layout)."""
        return make_controller(self.controller, self.layout.n_in, self.layout.n_hidden, self.layout.n_out)

    @property
    def genome_length(self) -> int:
        return self.make_controller().genome_length


def save_genome(path, gf: GenomeFile) -> Path:
    """Write atomically (temp file + rename): a kill or a full disk mid-write never leaves a half
    file or a temporary one. An OSError (full disk, read-only, not a directory) names ``path``."""
    path = Path(path)
    genome = np.ascontiguousarray(gf.genome, dtype=np.float64)
    if gf.tag_trigger not in TAG_TRIGGERS:
        raise GenomeError(f"{path}: tag_trigger {gf.tag_trigger!r} is not one of {TAG_TRIGGERS}")
    extra = {} if gf.tag_trigger == "level" else {"tag_trigger": np.array(gf.tag_trigger)}
    if gf.controller != "feedforward":
        extra["controller"] = np.array(gf.controller)
    try:
        length = gf.genome_length
    except ValueError as exc:  # an unknown controller
        raise GenomeError(f"{path}: {exc}") from None
    if genome.shape != (length,):
        raise GenomeError(
            f"{path}: genome has {genome.size} genes, {gf.controller} {gf.layout.describe()} needs {length}"
        )
    try:
        provenance = json.dumps(gf.provenance, sort_keys=True, allow_nan=False)
    except ValueError:
        raise GenomeError(f"{path}: provenance holds a NaN or infinite number (JSON has none)") from None
    if gf.scenario is not None:
        _check_scenario(path, gf.scenario, gf.tag_trigger, gf.layout)
        try:
            extra["scenario"] = np.array(json.dumps(gf.scenario, sort_keys=True, allow_nan=False))
        except ValueError:
            raise GenomeError(f"{path}: scenario holds a NaN or infinite number (JSON has none)") from None
    try:
        if path.parent.exists() and not path.parent.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, f"{path.parent} is not a directory", str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise named_os_error(exc, path) from exc
    buf = io.BytesIO()  # the same bytes np.savez writes into a file
    np.savez(
        buf,
        format=np.array(FORMAT),
        genome=genome,
        layout=np.array([gf.layout.n_in, gf.layout.n_hidden, gf.layout.n_out], dtype=np.int64),
        model_version=np.array(gf.model_version, dtype=np.int64),
        experiment=np.array(gf.experiment),
        fitness=np.array(gf.fitness, dtype=np.float64),
        provenance=np.array(provenance),
        **extra,
    )
    atomic_write_bytes(path, buf.getvalue(), durable=False)
    return path


def _check_scenario(path: Path, scenario, tag_trigger: str, layout: Layout) -> None:  # noqa: ANN001
    """The recorded scenario agrees with the genome's own fields (tag trigger, layout)."""
    if not isinstance(scenario, dict):
        raise GenomeError(
            f"{path}: field 'scenario' must be {FIELDS['scenario']}, got JSON {type(scenario).__name__}"
        )
    if "tag_trigger" in scenario and scenario["tag_trigger"] != tag_trigger:
        raise GenomeError(
            f"{path}: field 'scenario' has tag_trigger {scenario['tag_trigger']!r}, the genome {tag_trigger!r}"
        )
    signals = layout.n_out - 2
    if scenario.get("signals", 0) != signals:
        raise GenomeError(
            f"{path}: field 'scenario' has signals {scenario.get('signals', 0)!r}, but the layout "
            f"{layout.describe()} has {signals}"
        )
    if "cooperative" in scenario and scenario["cooperative"] != (layout.n_in - signals == 9):
        raise GenomeError(
            f"{path}: field 'scenario' has cooperative {scenario['cooperative']!r}, but the layout is "
            f"{layout.describe()}"
        )


def _json_object(path: Path, data: dict, key: str) -> dict:
    """Field ``key``: a 0-d string holding a JSON object with finite numbers only."""
    text = _string(path, data, key)
    try:
        value = json.loads(text, parse_constant=_finite_json_constant)
    except ValueError as exc:  # JSONDecodeError is a ValueError, and so is a NaN constant
        raise GenomeError(f"{path}: field '{key}' is not JSON with finite numbers ({exc})") from None
    if not isinstance(value, dict):
        raise GenomeError(f"{path}: field '{key}' must be {FIELDS[key]}, got JSON {type(value).__name__}")
    return value


def _string(path: Path, data: dict, key: str) -> str:
    """Field ``key``: a 0-d unicode string."""
    value = data[key]
    if value.shape != () or value.dtype.kind != "U":
        raise GenomeError(f"{path}: field '{key}' must be {FIELDS[key]}, got {_what(value)}")
    return str(value)


def _what(value: np.ndarray) -> str:
    """How a field looks, for an error message: dtype, shape and (when small) the value."""
    shown = f" {value.tolist()!r}" if value.size <= 4 else ""
    return f"{value.dtype} of shape {value.shape}{shown}"


def _finite_json_constant(name: str):
    raise ValueError(f"{name} is not a finite number")


def load_genome(path, expect_layout: Layout | None = None) -> GenomeFile:
    """Read and check a genome file (module docstring); a GenomeError names the file and field."""
    path = Path(path)
    if not path.is_file():
        raise GenomeError(f"{path}: no such genome file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise GenomeError(f"{path}: not a genome file (.npz): {exc}") from None
    for key in REQUIRED_FIELDS:
        if key not in data:
            raise GenomeError(f"{path}: field '{key}' is missing (is this a mavswarm genome file?)")
    if _string(path, data, "format") != FORMAT:
        raise GenomeError(f"{path}: field 'format' is {str(data['format'])!r}, expected {FORMAT!r}")
    unknown = sorted(set(data) - set(FIELDS))
    if unknown:
        raise GenomeError(
            f"{path}: field '{unknown[0]}' is not one this mavswarm knows (known: "
            f"{', '.join(FIELDS)}); was the file written by a newer version?"
        )
    mv = data["model_version"]
    if mv.shape != () or mv.dtype.kind not in "iu":
        raise GenomeError(f"{path}: field 'model_version' must be {FIELDS['model_version']}, got {_what(mv)}")
    version = int(mv)
    if version != MODEL_VERSION:
        raise GenomeError(
            f"{path}: field 'model_version' is {version}; this mavswarm flies model version {MODEL_VERSION}"
        )
    lay = data["layout"]
    if (
        lay.shape != (3,)
        or lay.dtype.kind not in "iu"
        or not 0 <= lay[2] - 2 <= SIGNALS_MAX
        or lay[0] - (lay[2] - 2) not in (7, 9)
        or lay[1] < 1
    ):
        raise GenomeError(f"{path}: field 'layout' must be {FIELDS['layout']}, got {_what(lay)}")
    layout = Layout(int(lay[0]), int(lay[1]), int(lay[2]))
    controller = _string(path, data, "controller") if "controller" in data else "feedforward"
    try:
        length = make_controller(controller, layout.n_in, layout.n_hidden, layout.n_out).genome_length
    except ValueError as exc:
        raise GenomeError(f"{path}: field 'controller': {exc}") from None
    genome = data["genome"]
    if genome.dtype != np.float64:
        raise GenomeError(f"{path}: field 'genome' must be float64, got {genome.dtype}")
    if genome.shape != (length,):
        raise GenomeError(
            f"{path}: field 'genome' has shape {genome.shape}, {controller} {layout.describe()} "
            f"needs ({length},)"
        )
    bad = np.flatnonzero(~np.isfinite(genome))
    if bad.size:
        raise GenomeError(
            f"{path}: field 'genome' has {bad.size} non-finite genes (the first, gene {bad[0]}, "
            f"is {float(genome[bad[0]])!r}); a genome must be finite"
        )
    if expect_layout is not None and layout != expect_layout:
        raise GenomeError(
            f"{path}: layout {layout.describe()} does not fit this scenario, which needs "
            f"{expect_layout.describe()} (cooperative genomes are 9-input)"
        )
    trigger = _string(path, data, "tag_trigger") if "tag_trigger" in data else "level"
    if trigger not in TAG_TRIGGERS:
        raise GenomeError(
            f"{path}: field 'tag_trigger' is {trigger!r}, expected one of {', '.join(TAG_TRIGGERS)}"
        )
    experiment = _string(path, data, "experiment") if "experiment" in data else ""
    fitness = math.nan
    if "fitness" in data:
        fit = data["fitness"]
        if fit.shape != () or fit.dtype != np.float64 or np.isinf(fit):
            raise GenomeError(f"{path}: field 'fitness' must be {FIELDS['fitness']}, got {_what(fit)}")
        fitness = float(fit)
    prov = _json_object(path, data, "provenance") if "provenance" in data else {}
    scenario = None
    if "scenario" in data:
        scenario = _json_object(path, data, "scenario")
        _check_scenario(path, scenario, trigger, layout)
    return GenomeFile(
        genome=genome,
        layout=layout,
        model_version=version,
        experiment=experiment,
        fitness=fitness,
        provenance=prov,
        tag_trigger=trigger,
        controller=controller,
        scenario=scenario,
    )
