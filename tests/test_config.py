"""Experiment configs: the shipped files match the paper's experiments and budgets; bad files are
refused by the dotted key's name; to_toml -> load gives back the same config."""

import dataclasses
from pathlib import Path

import pytest

from evolve.config import (
    ConfigError,
    ExperimentConfig,
    list_beyond_experiments,
    list_experiments,
    list_optimizer_experiments,
    list_variants,
    load_experiment,
    loads_experiment,
    to_toml,
    with_overrides,
)

# name: (map, target, divisor, cooperative, hidden, fitness, algorithm, sigma, generations, tests)
PAPER = {
    "prelim-plain": ("plain", "fixed", None, False, 15, "individual", "paper", False, 2500, 4),
    "prelim-downtown": ("downtown", "fixed", None, False, 15, "individual", "paper", False, 2500, 4),
    "A1": ("downtown", "evader", 2.0, False, 15, "individual", "paper", False, 2500, 4),
    "A2": ("downtown", "evader", 3.0, False, 15, "individual", "paper", False, 2500, 4),
    "A3": ("downtown", "evader", 4.0, False, 15, "individual", "paper", False, 2500, 4),
    "A4": ("downtown", "evader", 5.0, False, 15, "individual", "paper", False, 2500, 4),
    "A5": ("downtown", "evader", 6.0, False, 15, "individual", "paper", False, 2500, 4),
    "B-fixed": ("downtown", "fixed", None, True, 18, "cooperative", "paper", False, 5000, 12),
    "B-evader": ("downtown", "evader", 3.0, True, 18, "cooperative", "paper", False, 5000, 12),
    "C-unscaled": ("downtown", "fixed", None, True, 18, "cooperative", "variant_c", False, 5000, 12),
    "C-scaled": ("downtown", "fixed", None, True, 18, "cooperative", "variant_c", True, 5000, 12),
    "D-defense": ("defense", "fixed", None, False, 15, "generalization", "paper", False, 2000, 4),
}


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("name", sorted(PAPER))
def test_shipped_experiment_matches_the_paper(name):
    cfg = load_experiment(name)
    map_, target, divisor, coop, hidden, kind, algorithm, sigma, generations, tests = PAPER[name]
    assert cfg.name == name  # from the file's stem
    assert (cfg.world.map, cfg.world.target, cfg.world.evader_speed_divisor, cfg.world.cooperative) == (
        map_,
        target,
        divisor,
        coop,
    )
    assert cfg.network.hidden == hidden and cfg.n_inputs == (9 if coop else 7)
    assert cfg.network_layout == (cfg.n_inputs, hidden, 2)
    assert cfg.fitness.kind == kind
    assert (cfg.ga.algorithm, cfg.ga.sigma_scaling, cfg.ga.population) == (algorithm, sigma, 100)
    if algorithm == "paper":  # best 20 x 5 copies, p = 0.25, U[-0.5, 0.5]
        assert (cfg.ga.parents, cfg.ga.copies, cfg.ga.mutation_rate, cfg.ga.mutation_range) == (
            20,
            5,
            0.25,
            0.5,
        )
    else:  # 1 elite + 94 pairs + 5 immigrants, 3 neurons by U[-0.5, 0.5]
        assert (cfg.ga.pairs, cfg.ga.immigrants, cfg.ga.mutated_neurons, cfg.ga.mutation_range) == (
            94,
            5,
            3,
            0.5,
        )
    assert (cfg.budget.generations, cfg.budget.tests, cfg.budget.runs) == (generations, tests, 10)
    assert "Paper:" in cfg.description


def test_list_experiments_lists_all_twelve_with_descriptions():
    listed = list_experiments()
    assert sorted(n for n, _ in listed) == sorted(PAPER)
    assert all(desc for _, desc in listed)
    desc = dict(listed)
    assert "not state" in desc["B-evader"] and "/ 3" in desc["B-evader"]  # the assumed speed is said
    assert "fixed target is assumed" in desc["D-defense"]


def test_shipped_files_are_package_data():
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    import tomllib

    data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    assert "experiments/*.toml" in data["tool"]["setuptools"]["package-data"]["evolve"]


@pytest.mark.parametrize("name", sorted(PAPER))
def test_round_trip_to_toml_and_back(name):
    cfg = load_experiment(name)
    again = loads_experiment(to_toml(cfg))
    assert again == cfg
    assert to_toml(again) == to_toml(cfg)


def test_round_trip_of_edited_config_with_odd_strings(tmp_path):
    cfg = with_overrides(
        load_experiment("A3"),
        description='quote " backslash \\ tab\t newline\n — unicode',
        generations=7,
        mutation_rate=0.1,
        map="maps/my map.geojson",
    )
    path = write(tmp_path, "saved.toml", to_toml(cfg))
    assert load_experiment(path) == cfg


def test_to_toml_writes_every_key():
    text = to_toml(load_experiment("B-fixed"))
    for key in (
        "map",
        "target",
        "cooperative",
        "hidden",
        "kind",
        "algorithm",
        "population",
        "parents",
        "copies",
        "mutation_rate",
        "mutation_range",
        "sigma_scaling",
        "pairs",
        "immigrants",
        "mutated_neurons",
        "generations",
        "tests",
        "runs",
        "checkpoint_every",
        "flights_every",
    ):
        assert f"\n{key} = " in text
    assert "# evader_speed_divisor = (not set)" in text


def test_keys_added_later_are_written_only_off_their_default():
    """fitness.beta_without_tag came after runs existed: at its default it is not written, so an
    earlier run's config.toml (and the checkpoints' digest of it) is what the code writes now."""
    base = load_experiment("B-evader")
    assert base.fitness.beta_without_tag == "zero" and "beta_without_tag" not in to_toml(base)
    variant = load_experiment("B-evader-beta-team")
    text = to_toml(variant)
    assert '\nbeta_without_tag = "team_energy"' in text
    assert loads_experiment(text, source="x") == variant


def test_variants_are_shipped_apart_from_the_paper():
    names = [n for n, _ in list_variants()]
    bases = ["B-evader", "B-fixed", "C-scaled", "C-unscaled"]
    assert names == sorted(
        [f"{b}-beta-team" for b in bases]
        + [f"{b}-rising-tag" for b in bases]
        + [f"{b}-sonar-beam" for b in ("A2", "A5", "prelim-downtown")]
        + [f"{b}-beta-approached" for b in bases]
        + [f"{b}-beta-closest" for b in bases]
        + [f"A{i}-evader-clearance" for i in range(1, 6)]
        + [f"{b}-comm" for b in ("B-evader", "B-fixed")]
        + [f"{b}-impaired" for b in ("B-fixed", "prelim-downtown")]
    )
    assert not set(names) & {n for n, _ in list_experiments()}
    for name in names:
        # The studies of the tag-at-once optimum are variants of the earlier reading of beta.
        if name.endswith("-beta-team"):
            v, base = load_experiment(name), load_experiment(name.replace("-beta-team", "-beta-closest"))
            assert v.fitness.beta_without_tag == "team_energy"
            changed = {"fitness": base.fitness}
        elif name.endswith("-beta-approached"):
            v, base = (
                load_experiment(name),
                load_experiment(name.replace("-beta-approached", "-beta-closest")),
            )
            assert v.fitness.beta_approached_only and not base.fitness.beta_approached_only
            changed = {"fitness": base.fitness}
        elif name.endswith("-beta-closest"):
            v, base = load_experiment(name), load_experiment(name.removesuffix("-beta-closest"))
            assert (v.fitness.beta_of, base.fitness.beta_of) == ("closest_tag", "capturer")
            changed = {"fitness": base.fitness}
        elif name.endswith("-rising-tag"):
            v, base = load_experiment(name), load_experiment(name.replace("-rising-tag", "-beta-closest"))
            assert v.network.tag_trigger == "rising"
            changed = {"network": base.network}
        elif name.endswith("-evader-clearance"):
            v, base = load_experiment(name), load_experiment(name.removesuffix("-evader-clearance"))
            assert v.world.evader_clearance_m == 5.0 and base.world.evader_clearance_m == 0.0
            changed = {"world": base.world}
        elif name.endswith("-impaired"):
            v, base = load_experiment(name), load_experiment(name.removesuffix("-impaired"))
            keys = (
                "gps_noise_m",
                "compass_noise_deg",
                "sonar_noise_cm",
                "sensor_link_loss_p",
                "command_link_loss_p",
            )
            assert all(getattr(v.world, k) > 0 and getattr(base.world, k) == 0 for k in keys)
            assert v.world.sensor_link_delay_steps == v.world.command_link_delay_steps == 0
            changed = {"world": base.world}
        elif name.endswith("-comm"):
            v, base = load_experiment(name), load_experiment(name.removesuffix("-comm"))
            assert v.world.signals == 1 and base.world.signals == 0
            changed = {"world": base.world}
        else:
            v, base = load_experiment(name), load_experiment(name.removesuffix("-sonar-beam"))
            assert v.world.sonar_beam_deg == 30.0 and base.world.sonar_beam_deg == 0.0
            changed = {"world": base.world}
        assert (
            dataclasses.replace(v, name=base.name, description=base.description, **changed) == base
        )  # nothing else differs


def _check_world_key_added_later(base: str, variant: str, key: str, value: str, bad: tuple[str, ...]):
    """A world key added after runs existed: not written at its default (so earlier configs and
    their digests are unchanged), written and read back when set, refused out of range with the
    file and key named. Returns the variant's config."""
    assert key not in to_toml(load_experiment(base))
    v = load_experiment(variant)
    text = to_toml(v)
    assert f"\n{key} = {value}" in text
    assert loads_experiment(text, source="x") == v
    for b in bad:
        with pytest.raises(ConfigError, match=rf"exp\.toml: 'world\.{key}' must"):
            loads_experiment(text.replace(f"{key} = {value}", f"{key} = {b}"), source="exp.toml")
    return v


def test_sonar_beam_key():
    """world.sonar_beam_deg: 0 (rays) by default, at most 90."""
    _check_world_key_added_later("A5", "A5-sonar-beam", "sonar_beam_deg", "30.0", ("-1.0", "91.0", '"wide"'))


def test_evader_clearance_key():
    """world.evader_clearance_m: 0 by default, at most 10, refused with a fixed target; a --set
    that makes the target fixed drops it with the divisor."""
    variant = _check_world_key_added_later(
        "A2", "A2-evader-clearance", "evader_clearance_m", "5.0", ("-0.5", "10.5", '"far"')
    )
    with pytest.raises(
        ConfigError, match=r"fx\.toml: 'world\.evader_clearance_m' applies only to world\.target"
    ):
        loads_experiment(
            'name = "fx"\n[world]\ntarget = "fixed"\nevader_clearance_m = 2.0\n', source="fx.toml"
        )
    fixed = with_overrides(variant, **{"world.target": "fixed"})
    assert fixed.world.evader_clearance_m == 0.0 and fixed.world.evader_speed_divisor is None


def test_tag_trigger_key():
    """network.tag_trigger, added after runs existed: not written at its default; its choices are
    the network module's."""
    from autopilot.network import TAG_TRIGGERS
    from evolve.config import TAG_TRIGGERS as CONFIG_TAG_TRIGGERS

    assert CONFIG_TAG_TRIGGERS == TAG_TRIGGERS
    base = load_experiment("B-fixed")
    assert base.network.tag_trigger == "level" and "tag_trigger" not in to_toml(base)
    v = load_experiment("B-fixed-rising-tag")
    assert '\ntag_trigger = "rising"' in to_toml(v) and loads_experiment(to_toml(v), source="x") == v
    with pytest.raises(ConfigError, match=r"x\.toml.*network\.tag_trigger"):
        loads_experiment('name = "x"\n[network]\ntag_trigger = "edge"\n', source="x.toml")


def test_unknown_key_is_refused_by_name_with_suggestion(tmp_path):
    path = write(tmp_path, "B-fixed.toml", "[ga]\nmutaton_rate = 0.3\n")
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert str(err.value).endswith(
        "B-fixed.toml: unknown key 'ga.mutaton_rate' (did you mean 'mutation_rate'?)"
    )


def test_unknown_section_and_misplaced_key(tmp_path):
    with pytest.raises(ConfigError, match=r"x\.toml: unknown key 'budjet' \(did you mean 'budget'\?\)"):
        load_experiment(write(tmp_path, "x.toml", "[budjet]\ngenerations = 3\n"))
    with pytest.raises(ConfigError, match=r"unknown key 'world\.hidden' \(it belongs in \[network\]\)"):
        load_experiment(write(tmp_path, "y.toml", "[world]\nhidden = 18\n"))


@pytest.mark.parametrize(
    "body, message",
    [
        ('[ga]\npopulation = "100"', r"'ga\.population' must be an integer, got string '100'"),
        ("[ga]\npopulation = 100.0", r"'ga\.population' must be an integer, got float 100\.0"),
        ("[budget]\ntests = true", r"'budget\.tests' must be an integer, got boolean True"),
        ('[world]\ncooperative = "yes"', r"'world\.cooperative' must be true or false"),
        ('[ga]\nmutation_rate = "0.25"', r"'ga\.mutation_rate' must be a number"),
        ("world = 3", r"'world' must be a table"),
        ("name = 12", r"'name' must be a string"),
    ],
)
def test_wrong_type_is_refused_by_name(tmp_path, body, message):
    with pytest.raises(ConfigError, match=r"bad\.toml: " + message):
        load_experiment(write(tmp_path, "bad.toml", body + "\n"))


@pytest.mark.parametrize(
    "body, message",
    [
        ("[ga]\nmutation_rate = 1.5", r"'ga\.mutation_rate' must be <= 1, got 1\.5"),
        ("[budget]\ngenerations = 0", r"'budget\.generations' must be >= 1, got 0"),
        (
            "[world]\ntarget = 'evader'\nevader_speed_divisor = 1.0",
            r"'world\.evader_speed_divisor' must be > 1",
        ),
        (
            "[world]\ntarget = 'evade'",
            r"'world\.target' must be one of 'fixed', 'evader', got 'evade' "
            r"\(did you mean 'evader'\?\)",
        ),
        ("[fitness]\nkind = 'coop'", r"'fitness\.kind' must be one of"),
        (
            "[ga]\npopulation = 120",
            r"ga\.parents \* ga\.copies \(20 \* 5 = 100\) must equal ga\.population \(120\)",
        ),
        ("[ga]\nsigma_scaling = true", r"'ga\.sigma_scaling' applies only to algorithm 'variant_c'"),
        (
            "[ga]\nalgorithm = 'variant_c'\nimmigrants = 4",
            r"1 \+ 94 \+ 4 = 99\) must equal ga\.population \(100\)",
        ),
        (
            "[ga]\nalgorithm = 'variant_c'\nmutated_neurons = 18",
            r"exceeds the network's 17 non-input neurons",
        ),
        ("[world]\nevader_speed_divisor = 3.0", r"applies only to world\.target = 'evader'"),
        ("[ga]\nmutation_range = inf", r"'ga\.mutation_range' must be finite"),
        ("name = 'a b'", r"'name' must be letters, digits"),
        ("[budget\n", r"not valid TOML"),
    ],
)
def test_bad_value_is_refused_by_name(tmp_path, body, message):
    with pytest.raises(ConfigError, match=r"bad\.toml: .*" + message):
        load_experiment(write(tmp_path, "bad.toml", body + "\n"))


def test_missing_evader_divisor_is_refused(tmp_path):
    with pytest.raises(
        ConfigError,
        match=r"ev\.toml: 'world\.evader_speed_divisor' is required when world\.target = 'evader'",
    ):
        load_experiment(write(tmp_path, "ev.toml", "[world]\ntarget = 'evader'\n"))


def test_defaults_name_and_path_loading(tmp_path):
    cfg = load_experiment(write(tmp_path, "mine.toml", ""))
    assert cfg == ExperimentConfig(name="mine")  # every default is the paper's baseline
    assert (cfg.ga.population, cfg.ga.parents, cfg.ga.copies, cfg.budget.generations, cfg.budget.tests) == (
        100,
        20,
        5,
        2500,
        4,
    )
    assert load_experiment(str(tmp_path / "mine.toml")) == cfg
    named = load_experiment(write(tmp_path, "other.toml", 'name = "renamed"\n'))
    assert named.name == "renamed"
    with pytest.raises(ConfigError, match="no such experiment file"):
        load_experiment(tmp_path / "absent.toml")


def test_unknown_shipped_name_suggests():
    with pytest.raises(ConfigError, match=r"unknown experiment 'B-fixd' \(did you mean 'B-fixed'\?"):
        load_experiment("B-fixd")


def test_with_overrides():
    base = load_experiment("A1")
    cfg = with_overrides(base, generations=10, tests=None, **{"ga.population": 40, "parents": 8})
    assert (cfg.budget.generations, cfg.budget.tests, cfg.ga.population, cfg.ga.parents) == (10, 4, 40, 8)
    assert cfg.world == base.world and base.budget.generations == 2500  # the original is unchanged
    fixed = with_overrides(base, target="fixed")
    assert fixed.world.target == "fixed" and fixed.world.evader_speed_divisor is None
    assert (
        with_overrides(
            load_experiment("B-fixed"), target="evader", evader_speed_divisor=4
        ).world.evader_speed_divisor
        == 4.0
    )
    with pytest.raises(
        ConfigError, match=r"A1 \(overrides\): unknown key 'generatons' \(did you mean 'generations'\?\)"
    ):
        with_overrides(base, generatons=3)
    with pytest.raises(ConfigError, match=r"A1 \(overrides\): 'budget\.generations' must be >= 1"):
        with_overrides(base, generations=0)
    with pytest.raises(ConfigError, match=r"'world\.evader_speed_divisor' is required"):
        with_overrides(load_experiment("B-fixed"), target="evader")


def test_config_error_is_user_facing_value_error():
    assert issubclass(ConfigError, ValueError) and ConfigError.user_facing is True


def test_mav_gs_experiments_lists_the_paper_then_the_variants_the_optimizers_and_beyond(capsys):
    from ground_station.cli import main

    assert main(["experiments"]) == 0
    out = capsys.readouterr().out.splitlines()
    head = out.index("Variants (evolve/experiments/variants/; not part of `--experiments all`):")
    opt = out.index(
        "Other optimizers (evolve/experiments/optimizers/; docs/optimizers.md; not part of `--experiments all`):"
    )
    assert [line.split()[0] for line in out[:head] if line.strip()] == [n for n, _ in list_experiments()]
    assert [line.split()[0] for line in out[head + 1 : opt] if line.strip()] == [
        n for n, _ in list_variants()
    ]
    beyond = out.index(
        "Beyond the paper (evolve/experiments/beyond/; docs/beyond.md; not part of `--experiments all`):"
    )
    assert [line.split()[0] for line in out[opt + 1 : beyond] if line.strip()] == [
        n for n, _ in list_optimizer_experiments()
    ]
    assert [line.split()[0] for line in out[beyond + 1 :]] == [n for n, _ in list_beyond_experiments()]
