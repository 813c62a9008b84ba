"""``EstimateJournal``: each image's estimates kept on disk as an evaluation goes, so that a stopped run resumes and
several processes can share one split.

From a detector's boxes the training-free cascade takes about a minute for a busy image on a 2-core CPU, so a split
of 80 images is an hour or more. ``kspecpose evaluate`` writes every image's :class:`ImageEstimates` here (one file
per image, written atomically) before scoring it; run again with the same settings, it reads the images it has and
estimates only the rest. ``workers=N`` runs N processes that each estimate a share of the images into the same
journal, and the scoring reads them all. The journal belongs to one set of settings (its ``fingerprint``): a run with
other settings empties it first, and a finished evaluation removes it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.atomic import atomic_write, atomic_write_text

log = logging.getLogger(__name__)

_FINGERPRINT = "fingerprint.json"


def settings_fingerprint(settings: Any) -> str:
    """A short digest of JSON-able settings (sorted keys): what an evaluation's estimates depend on.

    Example:
        >>> settings_fingerprint({"a": 1, "b": [2, 3]}) == settings_fingerprint({"b": [2, 3], "a": 1})
        True
        >>> settings_fingerprint({"a": 1}) == settings_fingerprint({"a": 2})
        False
    """
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=12).hexdigest()


class EstimateJournal:
    """One estimate file per image index in ``folder``, for one set of settings.

    Args:
        folder: the journal's folder (created).
        fingerprint: :func:`settings_fingerprint` of the settings the estimates depend on. A folder written under
            another fingerprint is emptied (its estimates are of other settings), with a log line.
        fresh: empty the folder whatever its fingerprint (``kspecpose evaluate resume=false``).

    Example:
        >>> import tempfile
        >>> from kspecpose.evaluation.runner import ImageEstimates
        >>> d = Path(tempfile.mkdtemp()) / "journal"
        >>> j = EstimateJournal(d, "abc")
        >>> j.put(3, ImageEstimates(1, 7, [], 0.5))
        >>> EstimateJournal(d, "abc").get(3).im_id, EstimateJournal(d, "abc").done()
        (7, [3])
        >>> EstimateJournal(d, "other").get(3) is None  # other settings: emptied
        True
    """

    def __init__(self, folder: str | Path, fingerprint: str, fresh: bool = False) -> None:
        self.folder = Path(folder)
        self.fingerprint = str(fingerprint)
        stamp = self.folder / _FINGERPRINT
        if self.folder.is_dir():
            old = None
            if stamp.is_file() and not fresh:
                try:
                    old = json.loads(stamp.read_text()).get("fingerprint")
                except (OSError, ValueError):
                    old = None
            if old != self.fingerprint:
                n = len(list(self.folder.glob("image_*.pt")))
                if n:
                    log.info("%s: %d estimated images of other settings (or resume=false) removed: a fresh start", self.folder, n)
                shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if not stamp.is_file():
            atomic_write_text(stamp, json.dumps({"fingerprint": self.fingerprint}) + "\n")

    def _path(self, index: int) -> Path:
        return self.folder / f"image_{int(index):06d}.pt"

    def get(self, index: int, scene_id: int | None = None, im_id: int | None = None) -> Any | None:
        """The estimates of image ``index``, or ``None`` if it was not estimated, its file cannot be read, or it holds
        another image than ``scene_id`` / ``im_id`` (a split written again): the image is then estimated again."""
        path = self._path(index)
        if not path.is_file():
            return None
        try:
            # The journal's own files (dataclasses of tensors), written by this library.
            got = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001 - a damaged file is estimated again, not fatal
            log.warning("%s: unreadable (%s); the image is estimated again", path, exc)
            return None
        if (scene_id is not None and int(got.scene_id) != int(scene_id)) or (im_id is not None and int(got.im_id) != int(im_id)):
            log.warning("%s holds scene %s image %s, not scene %s image %s; the image is estimated again",
                        path, got.scene_id, got.im_id, scene_id, im_id)
            return None
        return got

    def put(self, index: int, estimates: Any) -> None:
        """Writes image ``index``'s estimates (atomically: a reader never sees half a file)."""
        KORNIA_CHECK(int(index) >= 0, f"EstimateJournal.put: image index must be >= 0, got {index}")
        atomic_write(self._path(index), lambda tmp: torch.save(estimates, tmp))

    def done(self) -> list[int]:
        """The image indices estimated so far, sorted."""
        return sorted(int(p.stem.split("_")[1]) for p in self.folder.glob("image_*.pt"))

    def remove(self) -> None:
        """Removes the journal (after a finished evaluation)."""
        shutil.rmtree(self.folder, ignore_errors=True)


__all__ = ["EstimateJournal", "settings_fingerprint"]
