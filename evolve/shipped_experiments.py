"""The experiments that ship with mavswarm (``evolve/experiments/``: the paper's; ``variants/``:
one choice of the paper's changed; ``optimizers/``: flown with a library's optimizer; ``beyond/``:
ours, past the paper's setting, with the files they read beside them), found by name, and an
experiment loaded by shipped name or by path (``load_experiment``).
"""

from importlib import resources
from pathlib import Path
from typing import Any

from evolve.config_keys import ConfigError, suggest
from evolve.config_schema import ExperimentConfig
from evolve.config_toml import loads_experiment

VARIANTS_DIR = "variants"  # evolve/experiments/variants/: shipped variants, not part of "all"
OPTIMIZERS_DIR = "optimizers"  # evolve/experiments/optimizers/: other optimizers, not part of "all"
BEYOND_DIR = "beyond"  # evolve/experiments/beyond/: past the paper (docs/beyond.md), not part of "all"


def _packaged_dir() -> Any:
    return resources.files("evolve").joinpath("experiments")


def _packaged_files(folder: str | None = None) -> dict[str, Any]:
    """Shipped experiment files by stem, sorted by stem: the paper's (``experiments/``), or with
    ``folder="variants"`` the variants kept to study where ours differ (``experiments/variants/``)."""
    base = _packaged_dir() if folder is None else _packaged_dir().joinpath(folder)
    if not base.is_dir():
        return {}
    found = {e.name[: -len(".toml")]: e for e in base.iterdir() if e.name.endswith(".toml")}
    return dict(sorted(found.items()))


def load_experiment(name_or_path: str | Path) -> ExperimentConfig:
    """An experiment by shipped name ("A1" -> evolve/experiments/A1.toml) or by path to a TOML file
    (a ``Path``, or a string that ends in ``.toml`` or contains a ``/``)."""
    text_name = str(name_or_path)
    if isinstance(name_or_path, Path) or text_name.endswith(".toml") or "/" in text_name or "\\" in text_name:
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such experiment file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read: {exc}") from None
        return loads_experiment(
            text, source=str(path), default_name=path.stem, base_dir=path.expanduser().resolve().parent
        )
    shipped = {
        **_packaged_files(BEYOND_DIR),
        **_packaged_files(OPTIMIZERS_DIR),
        **_packaged_files(VARIANTS_DIR),
        **_packaged_files(),
    }
    if text_name not in shipped:
        guess = suggest(text_name, list(shipped))
        hint = f"did you mean '{guess}'? " if guess else ""
        raise ConfigError(
            f"unknown experiment '{text_name}' ({hint}shipped: {', '.join(shipped)}; or give a path to a .toml file)"
        )
    entry = shipped[text_name]
    return loads_experiment(
        entry.read_text(encoding="utf-8"),
        source=entry.name,
        default_name=text_name,
        base_dir=Path(str(entry)).parent,
    )


def experiment_paths() -> list[tuple[str, Path]]:
    """(name, file) of every shipped experiment: the paper's, the variants, the other optimizers',
    the ones beyond the paper."""
    files = {
        **_packaged_files(),
        **_packaged_files(VARIANTS_DIR),
        **_packaged_files(OPTIMIZERS_DIR),
        **_packaged_files(BEYOND_DIR),
    }
    return [(stem, Path(str(e))) for stem, e in files.items()]


def list_experiments() -> list[tuple[str, str]]:
    """(name, description) of every shipped experiment of the paper, sorted by file name."""
    return [(cfg.name, cfg.description) for cfg in (load_experiment(stem) for stem in _packaged_files())]


def list_variants() -> list[tuple[str, str]]:
    """(name, description) of every shipped variant (``experiments/variants/``): an experiment of
    the paper with one choice changed, named ``<experiment>-<what changed>``."""
    return [
        (cfg.name, cfg.description)
        for cfg in (load_experiment(stem) for stem in _packaged_files(VARIANTS_DIR))
    ]


def list_optimizer_experiments() -> list[tuple[str, str]]:
    """(name, description) of every shipped experiment with an ``[optimizer]``
    (``experiments/optimizers/``): a paper experiment flown with an optimizer from a library."""
    return [
        (cfg.name, cfg.description)
        for cfg in (load_experiment(stem) for stem in _packaged_files(OPTIMIZERS_DIR))
    ]


def list_beyond_experiments() -> list[tuple[str, str]]:
    """(name, description) of every shipped experiment past the paper's setting
    (``experiments/beyond/``, docs/beyond.md): e.g. a team evolved on several maps."""
    return [
        (cfg.name, cfg.description) for cfg in (load_experiment(stem) for stem in _packaged_files(BEYOND_DIR))
    ]
