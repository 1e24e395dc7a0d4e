"""The scenes of an experiment: a split's raw scenarios read and preprocessed, and the stage-1 memo
(``Stage1Memo``) every experiment reads the frozen stage-1 outputs through."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from goirl_ref import model
from goirl_ref.scene.cache import RowStore, SceneCache, ScenarioFiles, prepare_cached
from goirl_ref.scene.preprocess import prepare_scenes
from goirl_ref.scene.npz import load_scenario_npz

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    def tqdm(x, **_):
        return x


def load_split_scenarios(data_dir=None, split="train", av2_dir=None, limit=None, lazy=False):
    """The raw ``Scenario``s of one split, from ``--data`` or ``--av2-dir`` (``prepare`` preprocesses
    them): ``<data_dir>/<split>/*.npz`` (generated) or ``<av2_dir>/<split>/*/`` (real Argoverse 2
    scenario folders), the first ``limit`` in name order. A list, or with ``lazy`` a
    ``scene.cache.ScenarioFiles`` that reads a file when indexed (nothing read yet). Raises ValueError
    when the folder is missing or empty."""
    if av2_dir is not None:
        from goirl_ref.scene.av2 import load_scenario
        folder = Path(av2_dir) / split
        items = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
        reader = load_scenario
    else:
        folder = Path(data_dir) / split
        items = sorted(folder.glob("*.npz")) if folder.is_dir() else []
        reader = load_scenario_npz
    if not items and av2_dir is not None:
        raise ValueError(f"load_split_scenarios: no scenarios in {folder} (--av2-dir expects "
                         f"<dir>/{split}/<scenario_id>/ folders, each with scenario_<id>.parquet and "
                         f"log_map_archive_*.json)")
    if not items:
        raise ValueError(f"load_split_scenarios: no scenarios in {folder} (generate them with `python -m goirl_ref "
                         f"generate --out {data_dir}` or pass --av2-dir)")
    files = ScenarioFiles(items[:limit], reader)
    return files if lazy else list(files)


def prepare(scenarios, config: model.GoIRLConfig):
    """Preprocess scenarios; keep those with a fully observed future of t_f steps whose focal agent
    is on the grid. Returns (scenes, kept scenarios, skipped: dict reason -> count)
    (``scene.preprocess.prepare_scenes`` with ``config.preprocess`` and ``config.stage2.t_f``)."""
    return prepare_scenes(scenarios, config.preprocess, config.stage2.t_f)


def prepare_split(scenarios, config: model.GoIRLConfig, cache_root=None):
    """``prepare`` in memory (``cache_root`` None: a list of SceneInputs) or through the scene cache in
    ``cache_root`` (a ``SceneCache``, read per batch; ``scenarios`` then a ``ScenarioFiles``, whose kept
    part is returned as one too). Returns (scenes, kept scenarios, skipped)."""
    if cache_root is None:
        return prepare(scenarios, config)
    if not isinstance(scenarios, ScenarioFiles):
        raise ValueError(f"prepare_split: the scene cache reads a ScenarioFiles (load_split_scenarios(..., "
                         f"lazy=True)), got {type(scenarios).__name__}")
    scenes, rows, skipped = prepare_cached(scenarios, scenarios.fingerprint(), config.preprocess, config.stage2.t_f,
                                           cache_root)
    return scenes, scenarios[rows], skipped


def _grids(scenes):
    return scenes[0].coarse_grid, scenes[0].fine_grid


class Stage1Memo:
    """The one stage-1 cache of every experiment: the frozen ``model.stage1_outputs`` of a list of scenes.

    ``rows(idx)`` (int, list, array or slice) -> a dict of arrays stacked over ``idx``, the form
    ``model.stage2_loss_and_grads`` and ``model.predict_from_stage1`` read; ``all()`` -> the same for
    every scene; ``fill(progress)`` encodes every scene up front. Scenes not yet encoded are encoded
    in the order asked for, ``batch_size`` per stage-1 pass (a scene's last bits depend on its batch).
    Stage 1 is frozen during stage 2 and every ablation visits the scenes in the same order, so a long
    split is only encoded for the scenes the steps actually draw (each at most once)."""

    def __init__(self, params1, scenes, config, batch_size: int = 8):
        if batch_size < 1:
            raise ValueError(f"Stage1Memo: batch_size must be >= 1, got {batch_size}")
        self.params1, self.scenes, self.config, self.batch_size = params1, scenes, config, int(batch_size)
        # the rows of a SceneCache go to a temporary file in its folder (1.5 MB a scene at the small config)
        self.done = RowStore(scenes.folder) if isinstance(scenes, SceneCache) else {}
        self._stacked = None

    @classmethod
    def of_outputs(cls, outputs: dict) -> "Stage1Memo":
        """A memo holding given stacked stage-1 outputs ({key: (N, ...)}, e.g. edited ones): nothing to encode."""
        return cls(None, [None] * len(next(iter(outputs.values()))), None)._keep(outputs)

    def _keep(self, stacked) -> "Stage1Memo":
        self._stacked = stacked
        self.done = {i: {k: v[i] for k, v in stacked.items()} for i in range(len(self.scenes))}
        return self

    def _encode(self, missing, progress=False):
        for i in tqdm(range(0, len(missing), self.batch_size), desc="stage-1 outputs", disable=not progress):
            chunk = missing[i:i + self.batch_size]
            out = model.stage1_outputs(self.params1, [self.scenes[j] for j in chunk], self.config)
            for j, scene in enumerate(chunk):
                self.done[scene] = {k: v[j] for k, v in out.items()}

    def fill(self, progress=False) -> "Stage1Memo":
        """Encode every scene not yet encoded, in scene order; returns self."""
        self._encode([i for i in range(len(self.scenes)) if i not in self.done], progress)
        return self

    def rows(self, idx) -> dict:
        idx = np.atleast_1d(np.arange(len(self.scenes))[idx])
        self._encode([int(i) for i in dict.fromkeys(idx.tolist()) if int(i) not in self.done])
        got = [self.done[int(i)] for i in idx]    # one read per scene of a RowStore
        return {k: np.stack([row[k] for row in got]) for k in got[0]}

    def all(self, progress=False) -> dict:
        """Every scene's outputs stacked ({key: (N, ...)}); kept, and the per-scene rows become views of it."""
        if self._stacked is None:
            self._keep(self.fill(progress).rows(slice(None)))
        return self._stacked

