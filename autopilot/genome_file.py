"""Genome files (.npz): the flat genome, its network layout, the model version, the tag trigger
(field ``tag_trigger``, written only when not "level", so files from before it existed and
level-trigger files are byte-identical), the experiment it came from and free-form provenance. Written by ``mav-gs genome`` and ``mav-gs evolve``, read
by ``mav-gs replay``, ``mav-autopilot`` and the swarm. A file that is not one, or whose layout or
model version does not fit, is refused with a message naming the file and the field."""

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from autopilot.network import MODEL_VERSION, TAG_TRIGGERS, Layout

FORMAT = "mavswarm-genome"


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

    @property
    def cooperative(self) -> bool:
        return self.layout.n_in == 9


def save_genome(path, gf: GenomeFile) -> Path:
    """Write atomically (temp file + rename): a kill mid-write never leaves a half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    genome = np.ascontiguousarray(gf.genome, dtype=np.float64)
    if gf.tag_trigger not in TAG_TRIGGERS:
        raise GenomeError(f"{path}: tag_trigger {gf.tag_trigger!r} is not one of {TAG_TRIGGERS}")
    extra = {} if gf.tag_trigger == "level" else {"tag_trigger": np.array(gf.tag_trigger)}
    if genome.shape != (gf.layout.genome_length,):
        raise GenomeError(f"{path}: genome has {genome.size} genes, layout {gf.layout.describe()} needs "
                          f"{gf.layout.genome_length}")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, format=np.array(FORMAT), genome=genome,
                     layout=np.array([gf.layout.n_in, gf.layout.n_hidden, gf.layout.n_out], dtype=np.int64),
                     model_version=np.array(gf.model_version, dtype=np.int64),
                     experiment=np.array(gf.experiment), fitness=np.array(gf.fitness, dtype=np.float64),
                     provenance=np.array(json.dumps(gf.provenance, sort_keys=True)), **extra)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_genome(path, expect_layout: Layout | None = None) -> GenomeFile:
    path = Path(path)
    if not path.is_file():
        raise GenomeError(f"{path}: no such genome file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise GenomeError(f"{path}: not a genome file (.npz): {exc}") from None
    for key in ("format", "genome", "layout", "model_version"):
        if key not in data:
            raise GenomeError(f"{path}: field '{key}' is missing (is this a mavswarm genome file?)")
    if str(data["format"]) != FORMAT:
        raise GenomeError(f"{path}: field 'format' is {str(data['format'])!r}, expected {FORMAT!r}")
    version = int(data["model_version"])
    if version != MODEL_VERSION:
        raise GenomeError(f"{path}: field 'model_version' is {version}; this mavswarm flies model version "
                          f"{MODEL_VERSION}")
    lay = np.asarray(data["layout"]).ravel()
    if lay.shape != (3,) or lay[2] != 2 or lay[0] not in (7, 9) or lay[1] < 1:
        raise GenomeError(f"{path}: field 'layout' is {lay.tolist()}, expected [7 or 9, hidden >= 1, 2]")
    layout = Layout(int(lay[0]), int(lay[1]), int(lay[2]))
    genome = np.asarray(data["genome"], dtype=np.float64)
    if genome.shape != (layout.genome_length,):
        raise GenomeError(f"{path}: field 'genome' has shape {genome.shape}, layout {layout.describe()} needs "
                          f"({layout.genome_length},)")
    if not np.all(np.isfinite(genome)):
        raise GenomeError(f"{path}: field 'genome' has non-finite values")
    if expect_layout is not None and layout != expect_layout:
        raise GenomeError(f"{path}: layout {layout.describe()} does not fit this scenario, which needs "
                          f"{expect_layout.describe()} (cooperative genomes are 9-input)")
    trigger = str(data["tag_trigger"]) if "tag_trigger" in data else "level"
    if trigger not in TAG_TRIGGERS:
        raise GenomeError(f"{path}: field 'tag_trigger' is {trigger!r}, expected one of {', '.join(TAG_TRIGGERS)}")
    prov = {}
    if "provenance" in data:
        try:
            prov = json.loads(str(data["provenance"]))
        except json.JSONDecodeError:
            raise GenomeError(f"{path}: field 'provenance' is not JSON") from None
    return GenomeFile(genome=genome, layout=layout, model_version=version,
                      experiment=str(data.get("experiment", "")),
                      fitness=float(data.get("fitness", np.nan)), provenance=prov, tag_trigger=trigger)
