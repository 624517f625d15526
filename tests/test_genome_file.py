"""Genome files: the tag trigger field (written only when not "level", read back, refused when
unknown with the file and field named)."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.genome_file import GenomeError, GenomeFile, load_genome, save_genome
from autopilot.network import layout_for


def _gf(trigger: str = "level") -> GenomeFile:
    lay = layout_for(True)
    return GenomeFile(
        genome=np.linspace(-1, 1, lay.genome_length), layout=lay, experiment="t", tag_trigger=trigger
    )


def test_tag_trigger_round_trip_and_level_files_carry_no_field(tmp_path):
    level = save_genome(tmp_path / "level.npz", _gf())
    rising = save_genome(tmp_path / "rising.npz", _gf("rising"))
    with np.load(level) as z:
        assert "tag_trigger" not in z.files  # the same fields as files written before the key existed
    with np.load(rising) as z:
        assert str(z["tag_trigger"]) == "rising"
    assert load_genome(level).tag_trigger == "level"
    got = load_genome(rising)
    assert got.tag_trigger == "rising" and np.array_equal(got.genome, _gf().genome)


def test_unknown_tag_trigger_is_refused_naming_file_and_field(tmp_path):
    with pytest.raises(GenomeError, match=r"bad\.npz: tag_trigger 'edge'"):
        save_genome(tmp_path / "bad.npz", _gf("edge"))
    path = save_genome(tmp_path / "g.npz", _gf("rising"))
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["tag_trigger"] = np.array("edge")
    with open(tmp_path / "edited.npz", "wb") as fh:
        np.savez(fh, **data)
    with pytest.raises(
        GenomeError, match=r"edited\.npz: field 'tag_trigger' is 'edge', expected one of level, rising"
    ):
        load_genome(tmp_path / "edited.npz")


def test_mav_gs_genome_random_and_show(tmp_path, capsys):
    import json

    from ground_station.cli import main

    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["genome", "random", "--seed", "3", "--tag-trigger", "rising", "--out", str(a)]) == 0
    assert main(["genome", "random", "--seed", "3", "--cooperative", "--out", str(b)]) == 0
    ga, gb = load_genome(a), load_genome(b)
    assert ga.tag_trigger == "rising" and gb.tag_trigger == "level"
    assert ga.layout == layout_for(False) and gb.layout == layout_for(True)
    assert np.array_equal(ga.genome, np.random.default_rng(3).uniform(-1.0, 1.0, ga.layout.genome_length))
    capsys.readouterr()
    assert main(["genome", "show", str(a)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["tag_trigger"] == "rising" and info["layout"] == ga.layout.describe() and info["genes"] == 152
