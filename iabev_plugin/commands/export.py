"""``iabev export CONFIG CHECKPOINT --out DIR``: ONNX export + onnxruntime
parity (:mod:`iabev_plugin.deploy.onnx_export`)."""
from __future__ import annotations

import argparse

from iabev_plugin.utils.cli_args import int_in
from iabev_plugin.utils.config import CfgOptionsAction


def _opset_range():
    """Opsets the export can write: from the exporter's minimum (the BEV
    pooling's ScatterElements(add) and the dynamo op library) to the
    highest torch's ONNX exporter knows."""
    from iabev_plugin.deploy.onnx_export import MIN_OPSET
    try:
        from torch.onnx._constants import ONNX_MAX_OPSET
    except ImportError:          # a torch without the constant
        ONNX_MAX_OPSET = MIN_OPSET
    return MIN_OPSET, max(MIN_OPSET, int(ONNX_MAX_OPSET))


OPSET_RANGE = _opset_range()


def add_parser(sub) -> None:
    p = sub.add_parser(
        'export', help='export a checkpoint to ONNX and check onnxruntime '
                       'against PyTorch',
        description='Write DIR/model.onnx (the inference graph: images of '
                    'both frames, camera geometry and, for IA-BEV, the '
                    'per-cell 2D object map in; raw head maps and decoded '
                    'top-K candidates out) and DIR/parity.json (onnxruntime '
                    'vs PyTorch eager on K samples of the test split: max '
                    'abs / rel difference per output, mAP and NDS of both).')
    p.add_argument('config')
    p.add_argument('checkpoint')
    p.add_argument('--out', required=True, metavar='DIR',
                   help='output folder (new, empty or a previous export)')
    p.add_argument('--opset', type=int_in(*OPSET_RANGE), default=18,
                   help=f'ONNX opset ({OPSET_RANGE[0]}..{OPSET_RANGE[1]}; '
                   'default: %(default)s)')
    p.add_argument('--samples', type=int_in(1), default=8, metavar='K',
                   help='test-split samples of the parity run (default: '
                        '%(default)s)')
    p.add_argument('--threads', type=int_in(1), default=None,
                   help='onnxruntime intra-op threads (default: torch\'s)')
    p.add_argument('--cfg-options', nargs='+', action=CfgOptionsAction)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import iabev_plugin  # noqa: F401
    from iabev_plugin.deploy.onnx_export import PARITY_FILE, export_model
    from iabev_plugin.utils.io import check_outputs_apart

    # --out is replaced whole: it must not be, hold or lie in an input
    check_outputs_apart({'--out': args.out},
                        {'config': args.config, 'checkpoint': args.checkpoint})

    record = export_model(args.config, args.checkpoint, args.out,
                          opset=args.opset, samples=args.samples,
                          cfg_options=args.cfg_options, threads=args.threads)
    print(format_parity(record))
    print(f'written: {args.out}/model.onnx, {args.out}/{PARITY_FILE}')
    if not record['passed']:
        print('parity targets NOT met (see parity.json)')
        return 1
    return 0


def format_parity(record: dict) -> str:
    """A short table of the parity record."""
    lines = [f"{record['model']}: {record['samples']} samples, opset "
             f"{record['opset']}, export {record['export_seconds']:.1f} s",
             f"{'output':<20} {'max abs':>10} {'max rel':>10}"]
    for name, stats in record['outputs'].items():
        lines.append(f"{name:<20} {stats['max_abs']:>10.2e} "
                     f"{stats['max_rel']:>10.2e}")
    dec = record['decoded']
    lines.append(f"decoded: {dec['matched_fraction']:.4f} of the candidates "
                 f"matched, boxes max abs {dec['boxes_max_abs']:.2e}, "
                 f"scores max abs {dec['scores_max_abs']:.2e}")
    m = record['metrics']
    lines.append(f"mAP eager {m['eager']['mAP']:.4f} onnxruntime "
                 f"{m['onnxruntime']['mAP']:.4f} | NDS eager "
                 f"{m['eager']['NDS']:.4f} onnxruntime "
                 f"{m['onnxruntime']['NDS']:.4f}")
    lines.append(f"targets (head max abs <= {record['targets']['head_max_abs']}"
                 f", |mAP diff| <= {record['targets']['map_abs']}): "
                 f"{'met' if record['passed'] else 'NOT met'}")
    return '\n'.join(lines)
