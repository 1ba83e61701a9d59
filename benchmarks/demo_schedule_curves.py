"""Training-loss curves of runs of ``benchmarks/demo_schedule_search.py``
read from their logs (mmengine's 20-iteration window means), as a table
and a JSON record: for runs that a shared machine did not let finish, the
curves are what there is to compare.

    python benchmarks/demo_schedule_curves.py work_dirs/search_*.log \
        --out benchmarks/results/demo_schedule_curves.json
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys

LINE = re.compile(r'Iter\(train\) \[\s*(\d+)/(\d+)\]\s+lr: (\S+).*?'
                  r'time: (\S+)\s+data_time: (\S+)\s+grad_norm: (\S+)\s+'
                  r'loss: (\S+)(.*)')
TERM = re.compile(r'(\S+): (\S+)')


def read_curve(path: str) -> list:
    rows = []
    with open(path) as f:
        for line in f:
            m = LINE.search(line)
            if not m:
                continue
            it, total, lr, t, dt, gn, loss, rest = m.groups()
            terms = {k: float(v) for k, v in TERM.findall(rest)}
            rows.append(dict(
                iter=int(it), max_iters=int(total), lr=float(lr),
                seconds_per_iter=float(t), data_seconds=float(dt),
                grad_norm=float(gn), loss=float(loss),
                heatmap=sum(v for k, v in terms.items()
                            if k.endswith('loss_heatmap')),
                bbox=sum(v for k, v in terms.items()
                         if k.endswith('loss_bbox')),
                depth=terms.get('loss_depth')))
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('logs', nargs='+')
    p.add_argument('--out', default=None)
    args = p.parse_args()
    curves = {os.path.basename(path): read_curve(path) for path in args.logs}
    names = list(curves)
    print('| iter | ' + ' | '.join(f'{n} loss / heatmap / depth'
                                   for n in names) + ' |')
    print('|---' * (len(names) + 1) + '|')
    iters = sorted({r['iter'] for c in curves.values() for r in c})
    for it in iters:
        cells = []
        for n in names:
            r = next((r for r in curves[n] if r['iter'] == it), None)
            cells.append('-' if r is None else
                         f"{r['loss']:.2f} / {r['heatmap']:.2f} / "
                         f"{r['depth'] if r['depth'] is not None else 0:.2f}")
        print(f'| {it} | ' + ' | '.join(cells) + ' |')
    if args.out:
        tmp = args.out + '.tmp'
        with open(tmp, 'w') as f:
            json.dump(dict(note='20-iteration window means of the training '
                           'loss (train split of the pre-training world); '
                           'machine shared with other jobs, so the seconds '
                           'are inflated', curves=curves), f, indent=1)
        os.replace(tmp, args.out)
    return 0


if __name__ == '__main__':
    sys.exit(main())
