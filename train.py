"""Train one stage of the cascade: ``python train.py stage=refine loss=cosine`` (Hydra overrides)."""

import hydra
from omegaconf import DictConfig

from kspecpose.training import CONFIG_DIR, train


@hydra.main(config_path=str(CONFIG_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    result = train(cfg)
    for key in sorted(result.metrics):
        print(f"{key}: {result.metrics[key]:.4f}")
    if result.checkpoint:
        print(f"checkpoint: {result.checkpoint}")


if __name__ == "__main__":
    main()
