"""A user's FLAME head and MANO hand as decafsim assets: the head, its SSD stiffness, the hand.

``decafsim generate --head-model FLAME.pkl --hand-model MANO_RIGHT.pkl`` and ``decafsim stiffness
--head-model FLAME.pkl`` go through :class:`UserModels`, which names the files; each worker loads
them itself (the object is a few paths, cheap to send to processes and Ray tasks).

- :meth:`UserModels.head`: :func:`decafsim.io.load_head` of the FLAME model (its template is the
  skin; regions, named points and iBUG-68 landmarks by nearest-vertex transfer from the aligned
  default head; the skull is the user's, or the default skull moved by the same similarity),
  with as many identity and expression components as the episodes sample (12 each).
- :func:`flame_stiffness` / :meth:`UserModels.stiffness`: the SSD stiffness on the FLAME topology
  (paper Sec. 4.2): Eq. 15-16 of the template against the user's skull when one is given, else
  the default head's map carried over (:func:`decafsim.stiffness.transfer_default_stiffness`).
- :meth:`UserModels.hand`: :func:`decafsim.io.load_mano` of the MANO file.

A part not given (``head_model`` or ``hand_model`` ``None``) stays decafsim's own.
"""

import hashlib
import os
from dataclasses import dataclass

from ..errors import AssetError

__all__ = ["UserModels", "flame_stiffness", "EPISODE_COMPONENTS"]

EPISODE_COMPONENTS = 12
"""Identity and expression components of a FLAME head in the episodes: as many identity coefficients
as :func:`decafsim.data.actions.sample_episode` draws."""


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def flame_stiffness(head_model, skull=None, *, exponent: float = 4.0, max_distance: float | None = None, device=None):
    """SSD stiffness on the topology of a FLAME model file (paper Sec. 4.2, Eq. 15-16).

    Args:
        head_model: FLAME ``generic_model.pkl`` or ``.npz`` (:func:`decafsim.io.load_flame`).
        skull: the subject's skull mesh file [m], inside the FLAME template; ``None`` carries the
            default head's map over (:func:`decafsim.stiffness.transfer_default_stiffness`).
        exponent, max_distance, device: as :func:`decafsim.stiffness.ssd_stiffness`.

    Returns:
        :class:`~decafsim.stiffness.StiffnessMap` with one value per FLAME vertex.

    Raises:
        AssetError, MeshError: unreadable files, or a skull that is not inside the template.
    """
    from ..stiffness import ssd_stiffness, transfer_default_stiffness
    from .flame import load_flame

    if skull is None:
        model = load_flame(head_model, shape_count=0, expression_count=0)
        return transfer_default_stiffness(model.v_template, model.faces, exponent=exponent, max_distance=max_distance,
                                          device=device)
    from .head import load_head

    head = load_head(head_model, skull, shape_count=0, expression_count=0)
    return ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, exponent=exponent, max_distance=max_distance,
                         device=device)


@dataclass(frozen=True)
class UserModels:
    """The model files of a run in the user's topologies (paths; ``None`` = decafsim's own part).

    Attributes:
        head_model: FLAME ``generic_model.pkl`` / ``.npz``, or None for the default head.
        hand_model: MANO ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` / ``.npz``, or None for the default hand.
        skull: skull mesh file [m] inside the FLAME template (only with ``head_model``); None:
            the default skull moved onto the template, and the default head's stiffness map carried over.
    """

    head_model: str | None = None
    hand_model: str | None = None
    skull: str | None = None

    def __post_init__(self):
        if self.skull is not None and self.head_model is None:
            raise AssetError(f"{self.skull}: a skull goes with a FLAME head model; give --head-model too, "
                             f"or drop --skull for decafsim's own head")
        for path in (self.head_model, self.hand_model, self.skull):
            if path is not None and not os.path.isfile(path):
                raise AssetError(f"{path}: file not found. FLAME: flame.is.tue.mpg.de (generic_model.pkl); "
                                 f"MANO: mano.is.tue.mpg.de (MANO_RIGHT.pkl).")

    @classmethod
    def from_paths(cls, head_model=None, hand_model=None, skull=None):
        """The models named (absolute paths, so workers elsewhere find them), or None when none is."""
        if head_model is None and hand_model is None and skull is None:
            return None
        absolute = lambda p: None if p is None else os.path.abspath(os.fspath(p))  # noqa: E731
        return cls(absolute(head_model), absolute(hand_model), absolute(skull))

    def describe(self) -> dict:
        """The generator parameters of these files: their paths and sha256 (a resume must use the same files)."""
        out = {}
        for key in ("head_model", "hand_model", "skull"):
            path = getattr(self, key)
            if path is not None:
                out[key] = {"path": path, "sha256": _sha256(path)}
        return out

    def head(self, *, components: int = EPISODE_COMPONENTS):
        """The FLAME head as a :class:`~decafsim.assets.head.HeadAsset` (None without ``head_model``)."""
        if self.head_model is None:
            return None
        from .head import load_head

        return load_head(self.head_model, self.skull, shape_count=components, expression_count=components)

    def stiffness(self, head, *, device=None):
        """The head's SSD stiffness map: Eq. 15-16 against ``skull``, else the default head's map carried
        over (:func:`decafsim.stiffness.transfer_default_stiffness`). None without ``head_model``."""
        if self.head_model is None:
            return None
        from ..stiffness import ssd_stiffness, transfer_default_stiffness

        if self.skull is not None:
            return ssd_stiffness(head.V, head.F, head.skull_V, head.skull_F, device=device)
        return transfer_default_stiffness(head.V, head.F, device=device)

    def hand(self, side: str):
        """The MANO hand of ``side`` (None without ``hand_model``).

        Raises:
            AssetError: the file is a hand of the other side.
        """
        if self.hand_model is None:
            return None
        from .mano import load_mano

        hand = load_mano(self.hand_model)
        if hand.side != side:
            raise AssetError(f"{self.hand_model}: a {hand.side} MANO hand, but the episodes use the {side} hand; "
                             f"pass --hand {hand.side} (or the MANO_{side.upper()}.pkl file)")
        return hand
