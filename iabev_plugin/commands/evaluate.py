"""``iabev evaluate``: score an official nuScenes detection results file.

Any detector's ``results_nusc.json`` (``{'meta', 'results'}``, global frame)
is scored against the GT of our info file (numpy backend, no database) or by
the nuscenes-devkit's ``DetectionEval`` on the database (devkit backend).
``metrics_summary.json`` (and ``metrics_details.json``) are written into
``--out`` in the devkit's layout; the devkit's table is printed.
"""
from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path
from iabev_plugin.evaluation.nuscenes_metric import (
    BACKENDS, DETAILS_FILE, SUMMARY_FILE, load_info_file, run_devkit_eval)

EVAL_SETS = ('train', 'val', 'test', 'mini_train', 'mini_val')


def evaluate_file(results_json: str, infos: str, out_dir: str) -> dict:
    """Numpy backend: score ``results_json`` against the GT of ``infos``.

    Returns:
        The devkit-layout summary (also written to ``out_dir``).
    """
    from iabev_plugin.evaluation.nuscenes_eval import evaluate_boxes
    from iabev_plugin.evaluation.nuscenes_format import (
        check_sample_tokens, infos_to_gt, load_results_json,
        results_to_arrays, summary_with_meta, write_json)
    results, meta = load_results_json(results_json)
    info_content = load_info_file(infos)
    tokens = [info['token'] for info in info_content['data_list']]
    check_sample_tokens(results, tokens, name=str(results_json))
    tokens, gt, ego, racks = infos_to_gt(info_content, tokens, name=str(infos))
    if racks is None:
        print(f"note: {infos} has no 'category_name' on its instances; the "
              "devkit's bicycle-rack filter is skipped")
    pred = results_to_arrays(results, {t: i for i, t in enumerate(tokens)},
                             ego, name=str(results_json))
    result = evaluate_boxes(gt, pred, bike_racks=racks, sample_tokens=tokens)
    summary = summary_with_meta(result.serialize(), meta)
    out = Path(out_dir)
    write_json(out / SUMMARY_FILE, summary)
    write_json(out / DETAILS_FILE, result.serialize_details())
    return summary


def evaluate_file_devkit(results_json: str, data_root: str, version: str,
                         eval_set: str, out_dir: str) -> dict:
    """Devkit backend; its output files are moved into ``out_dir`` whole.

    The devkit writes into a temporary folder next to ``out_dir``; ``out_dir``
    is created only once the evaluation succeeded (a refused results file
    leaves nothing behind).
    """
    from iabev_plugin.utils.validation import (check_input_file,
                                               check_output_dir)
    from iabev_plugin.evaluation.nuscenes_format import load_results_json
    from iabev_plugin.utils.io import remove_stale_temporaries
    check_input_file(results_json, 'results file')
    load_results_json(results_json)     # its layout, with the file named
    out = check_output_dir(out_dir, '--out')
    out.parent.mkdir(parents=True, exist_ok=True)
    # the temporary folders of evaluations that were killed (SIGKILL)
    remove_stale_temporaries(
        out.parent, rf'\.{re.escape(out.name)}\.devkit-(?P<pid>\d+)-\w+')
    with tempfile.TemporaryDirectory(
            dir=out.parent, prefix=f'.{out.name}.devkit-{os.getpid()}-') as tmp:
        summary = run_devkit_eval(results_json, data_root, version, eval_set,
                                  tmp)
        out.mkdir(exist_ok=True)
        for name in (SUMMARY_FILE, DETAILS_FILE):
            os.replace(os.path.join(tmp, name), out / name)
    return summary


def _run(args: argparse.Namespace) -> int:
    from iabev_plugin.evaluation.nuscenes_eval import format_summary_table
    from iabev_plugin.utils.io import check_outputs_apart
    from iabev_plugin.utils.validation import check_output_dir
    check_output_dir(args.out, '--out')
    check_outputs_apart(
        {f'--out {name}': Path(args.out) / name
         for name in (SUMMARY_FILE, DETAILS_FILE)},
        {'results file': args.results, '--infos file': args.infos,
         'database tables': None if args.data_root is None
         else Path(args.data_root) / args.version})
    if args.backend == 'numpy':
        if args.infos is None:
            raise ValueError('--infos INFOS_PKL is required with the numpy '
                             'backend (the GT comes from the info file)')
        summary = evaluate_file(args.results, args.infos, args.out)
    else:
        if args.data_root is None:
            raise ValueError('--data-root is required with the devkit backend '
                             '(the GT comes from the database)')
        summary = evaluate_file_devkit(args.results, args.data_root,
                                       args.version, args.eval_set, args.out)
    if args.backend == 'numpy':          # the devkit prints its own table
        print(format_summary_table(summary))
    print(f'metrics written to {Path(args.out) / SUMMARY_FILE}')
    return 0


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        'evaluate', help='score a nuScenes detection results JSON (mAP, NDS)',
        description='Score an official-format nuScenes detection results '
                    'file (ours or any detector\'s) and write '
                    'metrics_summary.json in the devkit\'s layout.')
    parser.add_argument('results', metavar='RESULTS_JSON',
                        help="results file {'meta': ..., 'results': "
                             '{sample_token: [box, ...]}}, global frame')
    parser.add_argument('--infos', metavar='INFOS_PKL',
                        help='info file whose samples / GT are scored '
                             '(numpy backend)')
    parser.add_argument('--out', required=True, metavar='DIR',
                        help='output folder for metrics_summary.json')
    parser.add_argument('--backend', choices=BACKENDS, default='numpy',
                        help='numpy: our devkit-exact evaluation on the info '
                             'GT; devkit: nuscenes-devkit DetectionEval on '
                             'the database (default: %(default)s)')
    parser.add_argument('--data-root', metavar='DIR',
                        help='nuScenes root (devkit backend)')
    parser.add_argument('--version', default='v1.0-trainval',
                        help='database version (devkit backend, default: '
                             '%(default)s)')
    parser.add_argument('--eval-set', default='val', choices=EVAL_SETS,
                        help='split (devkit backend, default: %(default)s)')
    parser.set_defaults(func=_run)
