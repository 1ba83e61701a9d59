"""Class-balanced grouping and sampling (CBGS, Zhu et al. 2019), mmdet3d semantics."""
from __future__ import annotations

import copy
from typing import Dict, List, Union

import numpy as np
from mmengine.dataset import BaseDataset

from ..registry import DATASETS, build_in_scope


@DATASETS.register_module()
class CBGSDataset:
    """Resample a dataset so that every class has about the same number of
    samples.

    As mmdet3d's ``CBGSDataset``: for every class c collect the indices of the
    samples that contain it (``dataset.get_cat_ids``); a sample with k classes
    is counted k times, ``D`` = total count.  Each class then draws
    ``int(len(idx_c) * (1 / C) / (len(idx_c) / D)) = int(D / C)`` indices with
    replacement from its list.  Classes that no sample contains are skipped
    (mmdet3d would divide by zero).  The draw uses ``numpy`` with ``seed``, so
    the resampled index list is the same in every process.

    Args:
        dataset: the dataset (or its config); must implement ``get_cat_ids``.
        seed: seed of the draw.
        lazy_init: defer loading of the wrapped dataset.
    """

    def __init__(self, dataset: Union[BaseDataset, dict], seed: int = 0,
                 lazy_init: bool = False) -> None:
        if isinstance(dataset, dict):
            self.dataset = build_in_scope(DATASETS, dataset)
        elif hasattr(dataset, 'get_cat_ids'):
            self.dataset = dataset
        else:
            raise TypeError(f'dataset: expected a config dict or a dataset '
                            f'with get_cat_ids, got {type(dataset).__name__}')
        self.seed = seed
        self._metainfo = self.dataset.metainfo
        self._fully_initialized = False
        if not lazy_init:
            self.full_init()

    @property
    def metainfo(self) -> dict:
        return copy.deepcopy(self._metainfo)

    def full_init(self) -> None:
        if self._fully_initialized:
            return
        self.dataset.full_init()
        self.sample_indices = self._get_sample_indices()
        self._fully_initialized = True

    def class_sample_indices(self) -> Dict[int, List[int]]:
        """Class index -> indices of the samples containing it."""
        num_classes = len(self._metainfo['classes'])
        per_class: Dict[int, List[int]] = {c: [] for c in range(num_classes)}
        for idx in range(len(self.dataset)):
            for c in self.dataset.get_cat_ids(idx):
                if c < 0:
                    continue
                if c not in per_class:
                    raise ValueError(f'get_cat_ids({idx}) returned class {c}, '
                                     f'the dataset has {num_classes} classes')
                per_class[c].append(idx)
        return per_class

    def _get_sample_indices(self) -> List[int]:
        per_class = self.class_sample_indices()
        present = {c: v for c, v in per_class.items() if v}
        total = sum(len(v) for v in present.values())
        if not total:
            raise ValueError('CBGSDataset: the wrapped dataset has no sample '
                             'with a box of any class')
        per_draw = int(total / len(present))
        rng = np.random.default_rng(self.seed)
        indices: List[int] = []
        for c in sorted(present):
            indices += rng.choice(present[c], per_draw).tolist()
        return indices

    def _check(self) -> None:
        if not self._fully_initialized:
            self.full_init()

    def get_data_info(self, idx: int) -> dict:
        self._check()
        return self.dataset.get_data_info(self.sample_indices[idx])

    def get_cat_ids(self, idx: int):
        self._check()
        return self.dataset.get_cat_ids(self.sample_indices[idx])

    def __getitem__(self, idx: int):
        self._check()
        return self.dataset[self.sample_indices[idx]]

    def __len__(self) -> int:
        self._check()
        return len(self.sample_indices)
