"""``kspecpose generate key=value ...``: write a synthetic BOP dataset (Hydra overrides of ``conf/generate.yaml``)."""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

import kspecpose

CONFIG_DIR = Path(kspecpose.__file__).resolve().parents[1] / "conf"

USAGE = """usage: kspecpose generate [key=value ...]

Write a synthetic dataset of specular parts in the BOP format (resumable: rerun to finish).
Keys (defaults in conf/generate.yaml): output_dir, split, num_scenes, images_per_scene,
objects=[pulley,housing,nut,shaft,pulley_with_screw], units=auto|mm|cm|in|m, seed, width, height, image_format=jpg|png,
num_workers, backend=gl|torch, progress, scene.<SceneParams field>=...
Example: kspecpose generate output_dir=data/synth num_scenes=100 images_per_scene=10 objects=[pulley,nut]
"""


def compose(overrides: list[str]) -> DictConfig:
    """The generator config with Hydra overrides applied."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return hydra_compose(config_name="generate", overrides=list(overrides))


def run(cfg: DictConfig):
    """Run the generator as ``cfg`` says; returns :class:`~kspecpose.data.generate.GenerateResult`."""
    from kspecpose.data.generate import generate_dataset

    scene = OmegaConf.to_container(cfg.get("scene") or {}, resolve=True)
    assert isinstance(scene, dict)
    scene.update(width=int(cfg.width), height=int(cfg.height))
    objects = OmegaConf.to_container(cfg.objects, resolve=True) if cfg.get("objects") is not None else None
    return generate_dataset(
        output_dir=cfg.output_dir,
        objects=objects,  # type: ignore[arg-type]
        num_scenes=int(cfg.num_scenes),
        images_per_scene=int(cfg.images_per_scene),
        split=str(cfg.split),
        seed=int(cfg.seed),
        params=scene,  # type: ignore[arg-type]
        image_format=str(cfg.image_format),
        num_workers=int(cfg.num_workers),
        backend=str(cfg.backend),
        progress=bool(cfg.progress),
        units=str(cfg.get("units", "auto")),
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``argv`` are Hydra overrides (``key=value``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        print(OmegaConf.to_yaml(compose([])))
        return 0
    try:
        cfg = compose(argv)
        result = run(cfg)
    except Exception as exc:  # report config and data errors as one line, not a traceback
        from hydra.errors import HydraException

        if not isinstance(exc, (ValueError, FileNotFoundError, HydraException, KeyError)):
            raise
        print(f"kspecpose generate: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{result.output_dir / result.split}: {result.num_scenes} scenes ({result.generated} generated, {result.skipped} already complete), "
        f"{result.images} images in {result.seconds:.1f} s = {result.images_per_second:.2f} images/s"
    )
    if result.invisible:
        print(
            f"kspecpose generate: warning: {result.invisible} of {result.instances} generated instances have no visible pixel "
            "(px_count_visib 0); if that is most of them, check the parts' units and scene.distance_range",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
