"""The validation layer every ``iabev`` command shares for bad input.

Each check raises ``FileNotFoundError`` / ``ValueError`` / ``KeyError`` whose
message names the file, key or tensor and says what was expected; the CLI
prints it in one line (``docs/architecture.md``, "Validation").

* output paths: :func:`check_output_dir`, :func:`check_output_file` (never a
  traceback because an output is a file, a folder, or lies inside a file);
* input files: :func:`check_input_file`, :func:`read_json`,
  :func:`read_pickle` (the file is named when it is missing, a folder,
  truncated or not of its format);
* checkpoints: :func:`read_checkpoint`, :func:`checkpoint_state_dict`,
  :func:`check_finite_state_dict`, :func:`load_state_dict_checked` (strict
  by default: a checkpoint of another model is an error, not a log line);
* 2D masks: :func:`rle_run_lengths`, :func:`check_rle` (COCO compressed RLE
  whose runs must cover the image exactly), :func:`check_polygons`,
  :func:`check_uncompressed_rle`;
* numbers: :func:`check_number`, :func:`check_integer`, :func:`check_array`
  (matrices, boxes: shape and finiteness, the first bad element named);
* checkpoint content: :func:`check_state_dict_keys`,
  :func:`check_finite_state_dict` (also non-negative batch-norm variances),
  :func:`check_optimizer_state`.
"""
from __future__ import annotations

import json
import math
import os
import pickle
import re
from pathlib import Path
from typing import (Any, Dict, Iterable, List, Mapping, NamedTuple, Optional,
                    Sequence, Tuple, Union)

import numpy as np

PathLike = Union[str, os.PathLike]

# Checkpoint locations that are not local files (mmengine's other loaders).
_URL_RE = re.compile(r'^[A-Za-z][A-Za-z0-9+.\-]*://')
# Keys of a list shown in an error message before "... (N more)".
SHOWN_KEYS = 5


def short_list(items: Sequence[Any], limit: int = SHOWN_KEYS) -> str:
    """``[a, b, c] (and 7 more)``: a list for one line of an error message."""
    items = list(items)
    shown = ', '.join(repr(i) if isinstance(i, str) else str(i)
                      for i in items[:limit])
    more = f' (and {len(items) - limit} more)' if len(items) > limit else ''
    return f'[{shown}]{more}'


# ------------------------------------------------------------------ paths
def _file_ancestor(path: Path) -> Optional[Path]:
    """The nearest existing ancestor of ``path`` that is not a folder."""
    for parent in path.absolute().parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def check_output_dir(path: PathLike, what: str = 'output folder') -> Path:
    """An output folder must be a folder or not exist yet, and be creatable.

    Raises:
        ValueError: ``path`` is an existing file, or lies inside one (the
            message names both; nothing is created or changed).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f'{what} {path} is a file, expected a folder (it is '
                         'left as it is; pick another path)')
    blocker = _file_ancestor(path)
    if blocker is not None:
        raise ValueError(f'{what} {path}: {blocker} is a file, so no folder '
                         'can be made under it')
    return path


def check_output_file(path: PathLike, what: str = 'output file') -> Path:
    """An output file must not be a folder nor lie inside a file.

    Raises:
        ValueError: ``path`` is an existing folder, or an ancestor is a file.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f'{what} {path} is a folder, expected a file name')
    blocker = _file_ancestor(path)
    if blocker is not None:
        raise ValueError(f'{what} {path}: {blocker} is a file, not a folder')
    return path


def check_input_file(path: PathLike, what: str = 'file') -> Path:
    """An input file must exist and be a file.

    Raises:
        FileNotFoundError: nothing at ``path``.
        ValueError: ``path`` is a folder.
    """
    path = Path(os.path.expanduser(os.fspath(path)))
    if path.is_dir():
        raise ValueError(f'{what} {path} is a folder, expected a file')
    if not path.exists():
        raise FileNotFoundError(f'{what} {path} does not exist')
    return path


# ------------------------------------------------------------------ files
def read_json(path: PathLike, what: str = 'JSON file') -> Any:
    """``json.load`` of a file, with the file named in every error.

    Raises:
        FileNotFoundError / ValueError: missing, a folder, not UTF-8, or not
            valid JSON (truncated files included: the position is given).
    """
    path = check_input_file(path, what)
    try:
        with open(path, encoding='utf-8') as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f'{what} {path} is not valid JSON: {err.msg} at line '
                         f'{err.lineno} column {err.colno} (truncated or not '
                         'a JSON file?)') from err
    except UnicodeDecodeError as err:
        raise ValueError(f'{what} {path} is not a UTF-8 text file '
                         f'({err.reason} at byte {err.start})') from err


def read_pickle(path: PathLike, what: str = 'pickle file') -> Any:
    """``pickle.load`` of a file, with the file named in every error.

    Raises:
        FileNotFoundError / ValueError: missing, a folder, truncated or not a
            pickle.
    """
    path = check_input_file(path, what)
    with open(path, 'rb') as f:
        try:
            return pickle.load(f)
        except Exception as err:  # any garbage: EOFError, UnpicklingError, ...
            raise ValueError(f'{what} {path} is not a readable pickle '
                             f'({type(err).__name__}: {err}); is it truncated '
                             'or another kind of file?') from err


# ------------------------------------------------------------ checkpoints
def is_url(path: Any) -> bool:
    """``https://...``, ``torchvision://...``: not a local file."""
    return bool(_URL_RE.match(str(path)))


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def read_checkpoint(path: str, map_location: Optional[Any] = None) -> dict:
    """Read a checkpoint: local files weights-only (mmengine's globals
    allowed), other locations (``https://``, ``torchvision://``) through
    mmengine's loaders.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a folder, a truncated / corrupt file, or not a dict.
    """
    if is_url(path):
        from mmengine.runner.checkpoint import CheckpointLoader
        checkpoint = CheckpointLoader.load_checkpoint(path, map_location)
    else:
        from iabev_plugin.engine.checkpoint import safe_torch_load
        local = check_input_file(path, 'checkpoint')
        try:
            checkpoint = safe_torch_load(str(local), map_location=map_location)
        except Exception as err:   # truncated zip, not a torch file, ...
            raise ValueError(f'checkpoint {local} is not a readable PyTorch '
                             f'checkpoint ({_first_line(err)}); is it '
                             'truncated or another kind of file?') from err
    if not isinstance(checkpoint, dict):
        raise ValueError(f'checkpoint {path}: expected a dict (with a '
                         f"'state_dict'), got {type(checkpoint).__name__}")
    return checkpoint


def checkpoint_state_dict(checkpoint: Mapping, source: str,
                          revise_keys: Iterable[Tuple[str, str]] = (
                              (r'^module\.', ''),)) -> Dict[str, Any]:
    """The model weights of a checkpoint (``state_dict``, else the dict
    itself), with ``revise_keys`` regex substitutions applied to the names.

    Raises:
        ValueError: no tensors in it.
    """
    import torch
    state = checkpoint.get('state_dict', checkpoint)
    if not isinstance(state, Mapping) or not any(
            torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"checkpoint {source} holds no model weights (no "
                         "'state_dict' of tensors)")
    check_state_dict_keys(state, f'checkpoint {source}')
    metadata = getattr(state, '_metadata', None)
    out = type(state)() if isinstance(state, dict) else {}
    for key, value in state.items():
        for pattern, repl in revise_keys:
            key = re.sub(pattern, repl, key)
        out[key] = value
    if metadata is not None:
        out._metadata = metadata   # per-module versions, as torch saves them
    return out


def check_state_dict_keys(state: Mapping, source: str) -> None:
    """The names of a state dict must be strings (``torch.save`` of a dict
    with int keys loads, and then every key lookup fails far away).

    Raises:
        ValueError: naming a key that is not a string and its type.
    """
    bad = [k for k in state if not isinstance(k, str)]
    if bad:
        raise ValueError(f'{source}: state_dict keys must be parameter names '
                         f'(strings), got {len(bad)} key(s) of type '
                         f'{type(bad[0]).__name__}, e.g. {short_list(bad, 3)}')


# Batch-norm buffers that are variances: a negative one is a broken file (its
# square root in the forward pass is NaN).
_VARIANCE_SUFFIXES = ('running_var',)


def check_finite_state_dict(state: Mapping[str, Any], source: str) -> None:
    """Every floating-point tensor of ``state`` must be finite, its keys
    strings and its batch-norm ``running_var`` buffers non-negative.

    Raises:
        ValueError: naming the tensors that hold NaN or infinity, a negative
            variance, or a key that is not a string.
    """
    import torch
    check_state_dict_keys(state, source)
    bad = [k for k, v in state.items()
           if torch.is_tensor(v) and (v.is_floating_point() or v.is_complex())
           and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f'{source}: {len(bad)} tensor(s) hold NaN or '
                         f'infinite values, e.g. {short_list(bad, 3)} (weights '
                         'of a diverged training run?)')
    negative = [k for k, v in state.items()
                if k.endswith(_VARIANCE_SUFFIXES) and torch.is_tensor(v)
                and v.is_floating_point() and bool((v < 0).any())]
    if negative:
        raise ValueError(f'{source}: {len(negative)} batch-norm variance(s) '
                         f'are negative, e.g. {short_list(negative, 3)}; '
                         'expected running_var >= 0 (a corrupt or hand-edited '
                         'checkpoint?)')


def _non_finite_paths(value: Any, path: str, out: List[str]) -> None:
    """Collect the paths of non-finite tensors / floats inside ``value``."""
    import torch
    if torch.is_tensor(value):
        if (value.is_floating_point() or value.is_complex()) and not bool(
                torch.isfinite(value).all()):
            out.append(path)
    elif isinstance(value, float):
        if not math.isfinite(value):
            out.append(path)
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _non_finite_paths(v, f'{path}.{k}', out)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _non_finite_paths(v, f'{path}[{i}]', out)


def check_optimizer_state(checkpoint: Mapping, source: str) -> None:
    """The optimizer state of a training checkpoint (``checkpoint['optimizer']``,
    mmengine's ``OptimWrapper.state_dict()``, one per wrapper for a dict of
    wrappers): finite moments and hyper-parameters, learning rates >= 0.

    Raises:
        ValueError: naming the entry (``optimizer.state.3.exp_avg``,
            ``optimizer.param_groups[0].lr``) and what was expected.
    """
    optimizer = checkpoint.get('optimizer')
    if optimizer is None:
        return
    if not isinstance(optimizer, Mapping):
        raise ValueError(f"{source}: 'optimizer' must be an optimizer state "
                         f'dict, got {type(optimizer).__name__}')
    bad: List[str] = []
    _non_finite_paths(optimizer, 'optimizer', bad)
    if bad:
        raise ValueError(f'{source}: {len(bad)} optimizer state entr'
                         f'{"y holds" if len(bad) == 1 else "ies hold"} NaN or '
                         f'infinite values, e.g. {short_list(bad, 3)} (resume '
                         'from an earlier checkpoint)')
    wrappers = [optimizer] if 'param_groups' in optimizer else [
        v for v in optimizer.values() if isinstance(v, Mapping)]
    for wrapper in wrappers:
        for i, group in enumerate(wrapper.get('param_groups') or []):
            if isinstance(group, Mapping) and 'lr' in group:
                check_number(group['lr'], f'{source}: optimizer.param_groups'
                             f'[{i}].lr', low=0.0)


class LoadReport(NamedTuple):
    """Keys a :func:`load_state_dict_checked` call could not match."""
    missing_keys: List[str]
    unexpected_keys: List[str]


def load_state_dict_checked(model, state: Mapping[str, Any], source: str,
                            strict: bool = True, logger=None) -> LoadReport:
    """Load ``state`` into ``model``; missing / unexpected keys are an error
    unless ``strict=False``.

    The keys compared are those ``model.load_state_dict(state, strict=False)``
    reports, i.e. after the model's own ``_load_from_state_dict`` /
    load-state-dict hooks ran: a model that remaps old names counts them as
    matched.  Non-finite weights and shape mismatches are errors either way.

    Args:
        model: the receiving ``nn.Module`` (not a DDP wrapper).
        state: name -> tensor.
        source: what to call the weights in messages (the checkpoint path).
        strict: refuse any missing or unexpected key.
        logger: where a partial load (``strict=False``) is reported.

    Raises:
        ValueError: non-finite tensors, tensors of another shape, or (strict)
            missing / unexpected keys.
    """
    check_finite_state_dict(state, f'checkpoint {source}')
    name = type(model).__name__
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as err:   # torch reports shape mismatches even then
        lines = [ln.strip() for ln in str(err).splitlines()[1:] if ln.strip()]
        raise ValueError(f'checkpoint {source} does not fit the {name} model: '
                         f'{"; ".join(lines[:2]) or _first_line(err)}'
                         + (f' (and {len(lines) - 2} more)' if len(lines) > 2
                            else '')) from err
    report = LoadReport(list(result.missing_keys), list(result.unexpected_keys))
    if report.missing_keys or report.unexpected_keys:
        parts = []
        if report.missing_keys:
            parts.append(f'{len(report.missing_keys)} model key(s) missing '
                         f'from it, e.g. {short_list(report.missing_keys, 3)}')
        if report.unexpected_keys:
            parts.append(f'{len(report.unexpected_keys)} key(s) the model '
                         f'does not have, e.g. '
                         f'{short_list(report.unexpected_keys, 3)}')
        detail = '; '.join(parts)
        if strict:
            raise ValueError(
                f'checkpoint {source} does not match the {name} model of the '
                f'config: {detail}. Is it a checkpoint of another config? '
                'Pass --no-strict to load only the matching weights')
        if logger is not None:
            logger.warning(f'partial load (--no-strict) of {source}: {detail}')
    return report


# ------------------------------------------------------------- RLE masks
_RLE_FIRST, _RLE_LAST = ord('0'), ord('0') + 63


def rle_run_lengths(counts: str) -> np.ndarray:
    """Run lengths of a COCO compressed RLE string (pycocotools'
    ``rleFrString``, checked): LEB128-like groups of 5-bit characters
    offset by 48, sign-extended, runs 3, 4, ... stored relative to the run
    two before.

    Raises:
        ValueError: an empty string, a character outside ``'0'..'o'``, a
            string that ends inside a number, or a negative run.
    """
    if not isinstance(counts, str) or not counts:
        raise ValueError(f'RLE counts must be a non-empty string, got '
                         f'{counts!r}'[:120])
    try:
        raw = np.frombuffer(counts.encode('ascii'), np.uint8)
    except UnicodeEncodeError as err:
        raise ValueError(f'RLE counts has a non-ASCII character at position '
                         f'{err.start}') from err
    bad = np.flatnonzero((raw < _RLE_FIRST) | (raw > _RLE_LAST))
    if len(bad):
        raise ValueError(f'RLE counts has character {chr(raw[bad[0]])!r} at '
                         f'position {bad[0]}; COCO compressed RLE uses only '
                         "'0'..'o'")
    c = raw.astype(np.int64) - _RLE_FIRST
    more = (c & 0x20) != 0
    if more[-1]:
        raise ValueError('RLE counts ends in the middle of a number '
                         '(truncated string?)')
    ends = np.flatnonzero(~more)
    starts = np.concatenate([[0], ends[:-1] + 1])
    if (ends - starts).max() >= 12:      # > 60 bits: no run is that long
        raise ValueError('RLE counts holds a number of more than 60 bits')
    group = np.repeat(np.arange(len(ends)), ends - starts + 1)
    shift = 5 * (np.arange(len(c)) - starts[group])
    values = np.zeros(len(ends), np.int64)
    np.add.at(values, group, (c & 0x1f) << shift)
    negative = (c[ends] & 0x10) != 0
    values[negative] -= np.int64(1) << (shift[ends][negative] + 5)
    runs = values.copy()
    runs[1::2] = np.cumsum(values[1::2])     # run m > 2 adds run m - 2
    runs[2::2] = np.cumsum(values[2::2])
    if (runs < 0).any():
        m = int(np.flatnonzero(runs < 0)[0])
        raise ValueError(f'RLE counts decodes to a negative run ({runs[m]}) '
                         f'at run {m}')
    return runs


def check_rle(seg: Any, where: str,
              image_hw: Optional[Tuple[int, int]] = None) -> Tuple[int, int]:
    """A COCO compressed RLE mask ``{'size': [H, W], 'counts': str}`` whose
    runs cover exactly ``H * W`` pixels (pycocotools decodes a shorter one
    to wrong pixels without a word).

    Args:
        seg: the segmentation entry.
        where: the file, image and instance, for the message.
        image_hw: the image size the mask must have, if known.

    Returns:
        ``(H, W)``.

    Raises:
        ValueError: naming ``where`` and what is wrong.
    """
    if not isinstance(seg, Mapping) or 'size' not in seg or 'counts' not in seg:
        raise ValueError(f'{where}: segmentation must be a COCO RLE dict with '
                         f"'size' and 'counts', got {type(seg).__name__}")
    size = seg['size']
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not
                       isinstance(v, bool) and v > 0 for v in size)):
        raise ValueError(f'{where}: segmentation size must be [H, W] with '
                         f'positive integers, got {size!r}')
    h, w = int(size[0]), int(size[1])
    if image_hw is not None and (h, w) != tuple(image_hw):
        raise ValueError(f'{where}: mask size {[h, w]} differs from the image '
                         f'size {list(image_hw)}')
    counts = seg['counts']
    if isinstance(counts, bytes):
        counts = counts.decode('ascii', errors='replace')
    try:
        runs = rle_run_lengths(counts)
    except ValueError as err:
        raise ValueError(f'{where}: {err}') from err
    total = int(runs.sum())
    if total != h * w:
        raise ValueError(f'{where}: RLE runs cover {total} pixels, the mask '
                         f'size {[h, w]} has {h * w} (a mask of another image '
                         'size, or a cut string?)')
    return h, w


def check_number(value: Any, where: str, low: Optional[float] = None,
                 high: Optional[float] = None) -> float:
    """A finite real number, within ``[low, high]`` when given.

    Raises:
        ValueError: naming ``where`` and the value.
    """
    if isinstance(value, (str, bytes)):
        # float('0.9') works, but a quoted number in a file is a type error
        raise ValueError(f'{where}: expected a number, got the string '
                         f'{value!r}')
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{where}: expected a number, got {value!r}') from None
    if isinstance(value, bool) or not math.isfinite(number):
        raise ValueError(f'{where}: expected a finite number, got {value!r}')
    if (low is not None and number < low) or (high is not None
                                              and number > high):
        raise ValueError(f'{where}: expected a number in [{low}, {high}], got '
                         f'{value!r}')
    return number


def check_integer(value: Any, where: str, low: Optional[int] = None,
                  high: Optional[int] = None) -> int:
    """An integer (not a bool, not a float), within ``[low, high]`` when given.

    Raises:
        ValueError: naming ``where`` and the value.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f'{where}: expected an integer, got {value!r}')
    if (low is not None and value < low) or (high is not None
                                             and value > high):
        bounds = (f'>= {low}' if high is None else
                  f'<= {high}' if low is None else f'in [{low}, {high}]')
        raise ValueError(f'{where}: expected an integer {bounds}, got {value!r}')
    return int(value)


def check_array(value: Any, where: str,
                shape: Optional[Sequence[Optional[int]]] = None,
                finite: bool = True) -> np.ndarray:
    """A numeric array (a matrix, a box) of ``shape`` (``None`` = any size
    along that axis) whose elements are finite.

    Returns:
        the value as a float64 array.

    Raises:
        ValueError: naming ``where``, the expected shape, or the first
            non-finite element (its index and value).
    """
    try:
        raw = np.asarray(value)
        # numpy turns '1.5' and True into numbers: in a file they are a
        # type error (a quoted number, a flag in a matrix)
        if raw.dtype.kind in 'USb':
            raise TypeError
        arr = raw.astype(np.float64)
    except (TypeError, ValueError):
        raise ValueError(f'{where}: expected numbers, got '
                         f'{str(value)[:80]}') from None
    if shape is not None and (arr.ndim != len(shape) or any(
            want is not None and got != want
            for got, want in zip(arr.shape, shape))):
        want = 'x'.join('N' if d is None else str(d) for d in shape)
        raise ValueError(f'{where}: expected a {want} array, got shape '
                         f'{list(arr.shape)}')
    if finite and not np.isfinite(arr).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f'{where}: expected finite numbers, element '
                         f'{list(idx)} is {arr[idx]}')
    return arr


def check_polygons(seg: Any, where: str,
                   image_hw: Optional[Tuple[int, int]] = None) -> None:
    """COCO polygons: a non-empty list of ``[x1, y1, x2, y2, ...]`` with at
    least three finite points each (pycocotools fails with a low-level
    error or returns an empty mask otherwise).

    Raises:
        ValueError: naming ``where``, the polygon and what was expected.
    """
    if not isinstance(seg, (list, tuple)) or not seg:
        raise ValueError(f'{where}: segmentation polygons must be a non-empty '
                         'list of [x1, y1, x2, y2, ...] lists, got '
                         f'{str(seg)[:60]}')
    for k, poly in enumerate(seg):
        if not isinstance(poly, (list, tuple)) or len(poly) < 6 \
                or len(poly) % 2:
            raise ValueError(f'{where}: segmentation polygon [{k}] must be a '
                             'list of at least 3 (x, y) points (an even count '
                             f'>= 6 of numbers), got {str(poly)[:60]}')
        for v in poly:
            check_number(v, f'{where}: segmentation polygon [{k}]')


def check_uncompressed_rle(seg: Any, where: str,
                           image_hw: Optional[Tuple[int, int]] = None
                           ) -> Tuple[int, int]:
    """COCO uncompressed RLE ``{'size': [H, W], 'counts': [int, ...]}``:
    non-negative integer runs covering exactly ``H * W`` pixels.

    Raises:
        ValueError: naming ``where`` and what is wrong.
    """
    size = seg.get('size') if isinstance(seg, Mapping) else None
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not
                       isinstance(v, bool) and v > 0 for v in size)):
        raise ValueError(f'{where}: segmentation size must be [H, W] with '
                         f'positive integers, got {size!r}')
    h, w = int(size[0]), int(size[1])
    if image_hw is not None and (h, w) != tuple(image_hw):
        raise ValueError(f'{where}: mask size {[h, w]} differs from the image '
                         f'size {list(image_hw)}')
    counts = seg['counts']
    if not counts or not all(isinstance(c, (int, np.integer)) and not
                             isinstance(c, bool) and c >= 0 for c in counts):
        raise ValueError(f'{where}: uncompressed RLE counts must be a '
                         'non-empty list of integers >= 0')
    if sum(int(c) for c in counts) != h * w:
        raise ValueError(f'{where}: RLE runs cover {sum(counts)} pixels, the '
                         f'mask size {[h, w]} has {h * w}')
    return h, w


# How far from orthonormal a stored rotation may be (float32 round trips of
# real nuScenes poses stay below 1e-6).
RIGID_ATOL = 1e-3


def check_rigid(value: Any, where: str) -> np.ndarray:
    """A finite 4x4 rigid transform: a rotation (orthonormal, determinant
    +1, within :data:`RIGID_ATOL`) and a translation, last row
    ``[0, 0, 0, 1]``.

    Raises:
        ValueError: naming ``where`` and what is wrong.
    """
    mat = check_array(value, where, (4, 4))
    if not np.allclose(mat[3], [0, 0, 0, 1], atol=RIGID_ATOL):
        raise ValueError(f'{where}: expected a rigid 4x4 transform with last '
                         f'row [0, 0, 0, 1], got {mat[3].tolist()}')
    rot = mat[:3, :3]
    if not (np.allclose(rot.T @ rot, np.eye(3), atol=RIGID_ATOL)
            and np.linalg.det(rot) > 0):
        raise ValueError(f'{where}: expected a rigid 4x4 transform, its 3x3 '
                         'rotation is not orthonormal with determinant +1')
    return mat


def check_class_list(classes: Sequence[str], where: str = 'classes'
                     ) -> None:
    """The output classes a user gives (``--classes``, an evaluator's ``classes``): a non-empty list of
    distinct nuScenes detection class names (a name outside them, e.g. a
    typo, could never match a dataset class: its instances would be kept
    in the file and silently never used).

    Raises:
        ValueError: naming ``where``, the unknown / repeated names and the
            known ones.
    """
    from iabev_plugin.structures.classes import NUSCENES_CLASSES
    if isinstance(classes, str) or not isinstance(classes, Sequence) \
            or not classes:
        raise ValueError(f'{where}: expected a non-empty list of class names, '
                         f'got {classes!r}')
    unknown = [c for c in classes if c not in NUSCENES_CLASSES]
    if unknown:
        raise ValueError(f'{where}: unknown class names {unknown}; expected '
                         f'names among {list(NUSCENES_CLASSES)}')
    repeated = sorted({c for c in classes if list(classes).count(c) > 1})
    if repeated:
        raise ValueError(f'{where}: {repeated} given more than once')
