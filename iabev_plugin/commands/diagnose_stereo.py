"""``iabev diagnose-stereo CONFIG CHECKPOINT``: SBL's stereo quality on the
val object pixels, overall and for static / moving objects."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.cli_args import int_in
from iabev_plugin.utils.config import CfgOptionsAction


def add_parser(sub) -> None:
    p = sub.add_parser('diagnose-stereo', help="SBL's stereo quality on val "
                       'object pixels (mu AbsRel, range misses, settled '
                       'rounds, mono vs fused), static vs moving')
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('--data-root', default=None)
    p.add_argument('--max-samples', type=int_in(1), default=None)
    p.add_argument('--out', default=None, help='JSON of the result')
    p.add_argument('--ann-file', default=None,
                   help='info file relative to the data root to diagnose '
                   'instead of val, e.g. the held-out train scenes '
                   'nuscenes_infos_train_holdout_h2.pkl of ablate --select')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    from iabev_plugin.apis.diagnose import diagnose_stereo
    from iabev_plugin.utils.io import check_outputs_apart
    check_outputs_apart({'--out': args.out},
                        {'config': args.config, 'checkpoint': args.checkpoint,
                         '--data-root': args.data_root})
    result = diagnose_stereo(args.config, args.checkpoint, args.data_root,
                             args.max_samples, args.out, args.cfg_options,
                             ann_file=args.ann_file)
    keys = ('cells', 'stereo_share', 'mu_AbsRel', 'range_miss', 'median_sigma', 'mono_AbsRel',
            'final_AbsRel', 'unsettled')
    print(f"  {'':<14}" + ''.join(f'{s:>10}' for s in result))
    for key in keys + tuple(k for k in next(iter(result.values()))
                            if k.startswith('settled_round')):
        print(f'  {key:<14}' + ''.join(f'{result[s].get(key, float("nan")):10.3f}'
                                       for s in result))
    return 0
