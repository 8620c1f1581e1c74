"""Which head and hand models fit an episode: :func:`episode_models` (``decafsim fit`` and the capture benchmark take
their models from it).

- a Decaf release episode: the release's FLAME and MANO (:mod:`decafsim.io.decaf.models`), its neck index files;
- an episode generated with a user's FLAME / MANO files (``decafsim generate --head-model --hand-model``): the
  files its generator parameters record (:func:`recorded_models`), each checked against its recorded sha256
  (:func:`user_models`), built as the generator built them (:class:`decafsim.io.UserModels`), cached per path and
  content;
- any other episode: decafsim's head and hand.

:func:`check_vertex_counts` refuses, in one line, models whose vertex counts are not the labels'.
"""

import functools
import os
from dataclasses import dataclass

import numpy as np

from ...errors import DatasetError
from .release import is_release_episode

__all__ = ["EpisodeModels", "episode_models", "user_models", "recorded_models", "check_vertex_counts", "USER_PARTS"]


@dataclass(frozen=True)
class EpisodeModels:
    """The head and hand models that fit an episode and the head vertex masks that go with them.

    Attributes:
        head: a :class:`~decafsim.assets.head.HeadAsset` (decafsim's head or a user's FLAME head, with a skull) or a
            :class:`~decafsim.assets.head_model.HeadModel` (a release's FLAME); ``fit_sequence`` takes either.
        hand: a :class:`~decafsim.assets.hand.HandModel` (decafsim's hand, a user's or the release's MANO).
        no_deformation: bool [V], head vertices whose predicted deformation is set to 0.
        no_contact: bool [V], head vertices whose predicted contact is set to 0.
        scored: bool [V], head vertices PVE, PVE† and DefE average over (:mod:`decafsim.capture.metrics`).
        topology: ``"flame"`` (a FLAME head and MANO hand: a release episode, or one generated with
            ``--head-model`` and ``--hand-model``), ``"decafsim"``, or for one user part only
            ``"flame+decafsim-hand"`` / ``"decafsim-head+mano"``.
    """

    head: object
    hand: object
    no_deformation: np.ndarray
    no_contact: np.ndarray
    scored: np.ndarray
    topology: str

    @property
    def head_vertex_count(self) -> int:
        """V, the vertex count of the head model."""
        return int(getattr(self.head, "model", self.head).vertex_count)


#: The model files a generated episode may name (generator parameters' ``models``): key, what it is, the flag.
USER_PARTS = (("head_model", "FLAME head model", "--head-model"), ("hand_model", "MANO hand model", "--hand-model"),
              ("skull", "skull mesh", "--skull"))


@functools.lru_cache(maxsize=16)
def _file_sha256(path: str, mtime_ns: int, size: int) -> str:
    from ..user_models import _sha256 as hash_file

    return hash_file(path)


def _sha256(path) -> str:
    """sha256 of a file (hex), hashed once per (path, modification time [ns], size [bytes])."""
    st = os.stat(path)
    return _file_sha256(os.fspath(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _user_head(head_model: str, skull, digest: str):
    """A user's FLAME head (:meth:`decafsim.io.UserModels.head`), loaded once per file content (``digest``)."""
    from ..user_models import UserModels

    return UserModels(head_model=head_model, skull=skull).head()


@functools.lru_cache(maxsize=4)
def _user_hand(hand_model: str, side: str, digest: str):
    """A user's MANO hand (:meth:`decafsim.io.UserModels.hand`), loaded once per file content (``digest``)."""
    from ..user_models import UserModels

    return UserModels(hand_model=hand_model).hand(side)


def recorded_models(episode) -> dict:
    """The model files a generated episode was made with: its episode.json's generator parameters' ``models``
    (:func:`decafsim.data.generate.generator_params`), ``{part: {"path", "sha256"}}`` for the parts of
    :data:`USER_PARTS` that were given; empty for decafsim's own head and hand."""
    meta = getattr(episode, "meta", None) or {}
    return dict((meta.get("generator") or {}).get("models") or {})


def user_models(episode, models=None):
    """The :class:`decafsim.io.UserModels` of a generated ``episode`` (None: decafsim's head and hand), each file
    checked against the sha256 its generator parameters record.

    Args:
        episode: an episode of a decafsim dataset (:class:`decafsim.data.dataset.Episode`).
        models: None, or a :class:`decafsim.io.UserModels` whose parts given replace the recorded files (the same
            files at another path, e.g. on another machine; ``--head-model`` / ``--hand-model`` / ``--skull`` of
            ``decafsim fit`` and ``decafsim benchmark capture``); a part with a recorded sha256 must match it.

    Raises:
        DatasetError: a recorded file is missing, or a file's sha256 is not the recorded one (one line naming it).
    """
    from ..user_models import UserModels

    recorded = recorded_models(episode)
    root = os.path.dirname(os.path.dirname(os.fspath(getattr(episode, "path", "") or "."))) or "."
    paths = {}
    for key, what, flag in USER_PARTS:
        rec = recorded.get(key) or {}
        path = getattr(models, key, None) if models is not None else None
        path = path or rec.get("path")
        if path is None:
            continue
        want = rec.get("sha256")
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: the {what} the episodes of {root} were generated with is missing; restore it "
                               f"or pass a copy with {flag} PATH (sha256 {want})")
        if want is not None and _sha256(path) != want:
            raise DatasetError(f"{path}: the {what} changed since the episodes of {root} were generated with it (sha256 "
                               f"{_sha256(path)[:16]}..., recorded {want[:16]}...); pass the original with {flag} PATH "
                               f"or generate the dataset again")
        paths[key] = path
    return UserModels.from_paths(**paths) if paths else None


def check_vertex_counts(episode, head, hand) -> None:
    """One-line DatasetError unless the models' head and hand vertex counts are those of the episode's labels
    (``head_vertices`` [T, V, 3], ``hand_vertices`` [T, Vk, 3]): it says which counts differ and what to pass."""
    L = episode.labels
    parts = []
    for name, model, label, flag in (("head", getattr(head, "model", head), "head_vertices", "--head-model FLAME.pkl"),
                                     ("hand", hand, "hand_vertices", "--hand-model MANO.pkl")):
        want = int(np.shape(L[label])[1])
        if int(model.vertex_count) != want:
            src = getattr(model, "source", "") or getattr(head, "source", "")
            parts.append((f"{label} has {want} vertices but the {name} model {int(model.vertex_count)} ({src})", flag))
    if parts:
        raise DatasetError(f"{getattr(episode, 'path', episode)}: {'; '.join(p for p, _ in parts)}; the episode is in "
                           f"another topology: pass the files it was generated with ({' '.join(f for _, f in parts)} to "
                           "decafsim fit / benchmark capture, models=UserModels.from_paths(...) to episode_models)")


def episode_models(episode, side=None, *, models=None) -> EpisodeModels:
    """:class:`EpisodeModels` of ``episode``: the models whose topologies its labels have.

    - An episode of a Decaf release (:class:`~decafsim.io.decaf.DecafEpisode`): the release's FLAME as a HeadModel
      (:meth:`~decafsim.io.decaf.models.FlameLayer.head_model`: 100 identity and 50 expression components, no pose
      correctives; the fit then uses uniform stiffness in Eq. 11, the release has no skull) and its right MANO hand. Deformation is zeroed on
      ``assets/FLAME_neck_idx.npy`` and contact on ``assets/neck_idx.npy``, where the release zeroes its labels.
      FLAME has no neck region to leave out of the scores: every vertex is scored, as the paper's PVE averages over
      all vertices of the reconstructed face mesh (Sec. 5.3) and DICE's public evaluator takes all 5023.
    - An episode generated with user models (``decafsim generate --head-model FLAME.pkl --hand-model MANO.pkl
      [--skull S]``; :func:`recorded_models`): the head and hand the generator built from the same files through
      :class:`decafsim.io.UserModels` (:func:`user_models` checks each file's sha256): the FLAME head as a
      HeadAsset with :data:`decafsim.io.user_models.EPISODE_COMPONENTS` (12) identity and expression components and
      its skull (the user's, or decafsim's moved onto the template by the alignment below), against which the fit
      computes the SSD stiffness of Eq. 11 (without a user skull the generator carried the default head's map over
      instead: a close map, not the same numbers), and the MANO hand; a part not given stays decafsim's. The neck
      is the generator's pinned region: ``head.regions["neck"]``, which :func:`decafsim.io.load_head` carries from
      decafsim's head to each FLAME vertex by its nearest vertex of the aligned default head (the same vertices
      the simulation held kinematic, so their ground-truth deformation is zero); it is zeroed (deformation and
      contact) and not scored, as on decafsim's head.
    - Any other episode: decafsim's default head (with its skull, for SSD stiffness) and hand; its ``neck``
      region is zeroed (deformation and contact) and not scored.

    ``side``: None takes the episode's ``hand_side`` (else right). ``models``: None, or a
    :class:`decafsim.io.UserModels` whose given parts replace the recorded files (:func:`user_models`). Models are
    cached (the release keeps its FLAME HeadModel and MANO; decafsim's assets are cached; a user's file is loaded
    once per path and content), so calling this once per episode costs nothing after the first.

    Raises:
        DatasetError: a left hand asked of a release, which has right-hand captures only; ``models`` with a release;
            a recorded model file missing or changed (:func:`user_models`); a generated episode whose labels' head or
            hand vertex count is not its models' (:func:`check_vertex_counts`).
        AssetError: a MANO file of the other side than ``side``.
    """
    if not is_release_episode(episode):
        from ...assets import default_hand, default_head

        if side is None:
            meta = getattr(episode, "meta", {}) or {}
            side = (meta.get("hand_side") or meta.get("params", {}).get("params", {}).get("hand_side")
                    or (meta.get("generator") or {}).get("hand_side") or "right")
        user = user_models(episode, models)
        if user is not None and user.head_model is not None:
            head = _user_head(user.head_model, user.skull, _sha256(user.head_model)
                              + ("" if user.skull is None else _sha256(user.skull)))
        else:
            head = default_head()
        if user is not None and user.hand_model is not None:
            hand = _user_hand(user.hand_model, side, _sha256(user.hand_model))
        else:
            hand = default_hand(side)
        check_vertex_counts(episode, head, hand)
        neck = np.asarray(head.regions.get("neck", np.zeros(head.vertex_count, bool)), bool)
        flame, mano = (user is not None and getattr(user, k) is not None for k in ("head_model", "hand_model"))
        topology = {(True, True): "flame", (True, False): "flame+decafsim-hand", (False, True): "decafsim-head+mano",
                    (False, False): "decafsim"}[flame, mano]
        return EpisodeModels(head=head, hand=hand, no_deformation=neck, no_contact=neck, scored=~neck,
                             topology=topology)
    release = episode.release
    if models is not None:
        raise DatasetError(f"{release.layout.flame_path}: a Decaf release is fitted with its own FLAME and MANO files; "
                           "drop --head-model / --hand-model / --skull")
    if side not in (None, "right"):
        raise DatasetError(f"{release.layout.mano_path}: the Decaf release captures the right hand only, "
                           f"{side!r} was asked; fit its episodes with the right hand")
    head = release.head_model
    V = head.vertex_count
    no_deformation, no_contact = (np.zeros(V, bool) for _ in range(2))
    no_deformation[release.neck[0]] = True
    no_contact[release.neck[1]] = True
    return EpisodeModels(head=head, hand=release.mano, no_deformation=no_deformation, no_contact=no_contact,
                         scored=np.ones(V, bool), topology="flame")
