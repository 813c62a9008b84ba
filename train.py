"""Train one stage of the cascade: ``python train.py stage=refine loss=cosine`` (Hydra overrides)."""

import os
import sys

import hydra
from omegaconf import DictConfig

from kspecpose.training import CONFIG_DIR, train


@hydra.main(config_path=str(CONFIG_DIR), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from kspecpose.data.bop_json import BopFormatError
    from kspecpose.objects.model import ObjectModelError
    from kspecpose.objects.object_set import ObjectSetMismatchError

    user_errors = (BopFormatError, ObjectModelError, ObjectSetMismatchError, FileNotFoundError)
    try:
        result = train(cfg)
    except Exception as exc:
        # The data or the objects are the user's to fix: the message names the file or field, with no traceback
        # (KSPECPOSE_DEBUG=1 shows it). Hydra wraps what a config's target raises: its cause is the message.
        cause = exc if isinstance(exc, user_errors) else exc.__cause__
        if not isinstance(cause, user_errors) or os.environ.get("KSPECPOSE_DEBUG"):
            raise
        print(f"train.py: {cause}", file=sys.stderr)
        sys.exit(2)
    for key in sorted(result.metrics):
        print(f"{key}: {result.metrics[key]:.4f}")
    if result.checkpoint:
        print(f"checkpoint: {result.checkpoint}")


if __name__ == "__main__":
    main()
