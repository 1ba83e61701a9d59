"""``iabev diagnose-stereo``: stereo quality of a trained IA-BEV / SBL model
on the val object pixels (:class:`~iabev_plugin.evaluation.stereo_diagnostics.StereoDiagnostics`)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Optional

import torch


def diagnose_stereo(config: str, checkpoint: str, data_root: Optional[str] = None,
                    max_samples: Optional[int] = None,
                    out: Optional[str] = None,
                    cfg_options: Optional[Dict[str, Any]] = None,
                    progress: bool = True, ann_file: Optional[str] = None,
                    protocol: Optional[Dict[str, Any]] = None
                    ) -> Dict[str, Dict[str, float]]:
    """Run the model over the val split (frame T depth only, no boxes) and
    return the stereo diagnostics per split (all / static / moving).

    ``ann_file``: an info file (relative to the data root) to read instead
    of the config's test split, e.g. the held-out train scenes of
    ``iabev ablate --select`` (``nuscenes_infos_train_holdout_h2.pkl``), so
    that levers are judged without reading val.  ``protocol``: written into
    the output JSON as is (how the checkpoint was obtained)."""
    from mmengine.dataset import pseudo_collate
    from mmengine.registry import DefaultScope

    from iabev_plugin.apis.demo import set_data_root
    from iabev_plugin.evaluation.stereo_diagnostics import StereoDiagnostics
    from iabev_plugin.registry import DATASETS, MODELS
    from iabev_plugin.utils import atomic_write
    from iabev_plugin.utils.config import load_config
    from iabev_plugin.utils.validation import check_input_file, check_output_file

    check_input_file(checkpoint, 'checkpoint')
    if out:
        check_output_file(out, '--out')
    cfg = load_config(config, cfg_options)
    if data_root is not None:
        set_data_root(cfg, cfg.get('data_root', data_root), data_root)
    if ann_file is not None:
        from iabev_plugin.apis.ablate import point_ann_files
        root = cfg.get('data_root', data_root or '')
        check_input_file(str(Path(root) / ann_file), '--ann-file')
        point_ann_files(cfg, root, test=ann_file)
    with DefaultScope.overwrite_default_scope('iabev'):
        model = MODELS.build(cfg.model)
        dataset = DATASETS.build(cfg.test_dataloader.dataset)
    if getattr(model, 'stereo', None) is None:
        raise ValueError(f'{config}: the model has no stereo (SBL) to diagnose')
    # the checked loader: NaN / negative-variance weights, int keys and
    # missing keys are named errors (mmengine's would diagnose NaN weights)
    from iabev_plugin.utils.validation import (checkpoint_state_dict,
                                               load_state_dict_checked,
                                               read_checkpoint)
    state = checkpoint_state_dict(read_checkpoint(checkpoint, 'cpu'),
                                  checkpoint)
    load_state_dict_checked(model, state, checkpoint, strict=True)
    model.eval()
    diag = StereoDiagnostics(model.view_transformer.depth_bins)
    total = len(dataset) if max_samples is None else min(len(dataset),
                                                          max_samples)
    with torch.no_grad():
        for i in range(total):
            data = model.data_preprocessor(pseudo_collate([dataset[i]]), False)
            samples = data['data_samples']
            _, depth_out = model.extract_feat(data['inputs'], samples)
            gt_depth = torch.stack([s.gt_depth for s in samples]).flatten(0, 1)
            gt_box = torch.stack([s.gt_depth_box for s in samples]).flatten(0, 1)
            vel = [s.gt_instances_3d.bboxes_3d[:, 7:9] for s in samples]
            diag.update(depth_out, gt_depth, gt_box, vel,
                        num_cams=data['inputs']['imgs'].shape[2])
            if progress and (i + 1) % 10 == 0:
                print(f'[diagnose-stereo] {i + 1}/{total}', flush=True)
    result = diag.compute()
    if out:
        with atomic_write(out) as f:
            json.dump(dict(config=config, checkpoint=checkpoint,
                           ann_file=ann_file or 'test split of the config',
                           samples=total, protocol=protocol or {},
                           splits=result), f, indent=1)
    return result
