"""Durable JSON-lines records and the resumable batch runner of long evaluations.

A batch (policy-evaluation trials, improvement-loop rollouts) appends one JSON line per
finished item to its results file, flushed and fsynced (:func:`append_record`), so a run
stopped anywhere resumes after its last whole item; :func:`read_records` skips a torn
last line. :func:`run_batch` runs the pending items under a progress bar: an item that
raises is logged to the errors file and skipped, the batch goes on. A run's settings file
is written once (atomically, :func:`write_json`); :func:`write_settings` checks that a
resumed run was started with the same settings.
"""

import json
import os
from pathlib import Path
import sys
import time
import traceback
from typing import Callable, Iterable, List, Mapping, Optional, Sequence, Tuple, TypeVar, Union

from tqdm import tqdm

PathLike = Union[str, Path]
Item = TypeVar('Item')


def append_record(path: Path, record: Mapping) -> None:
    """Append one JSON line and make it durable (flush + fsync).

    A torn last line (a crash mid-write) is ended first, so the new record stays whole.
    """
    torn = False
    if path.is_file() and path.stat().st_size:
        with path.open('rb') as handle:
            handle.seek(-1, os.SEEK_END)
            torn = handle.read(1) != b'\n'
    with path.open('a', encoding='utf-8') as handle:
        handle.write(('\n' if torn else '') + json.dumps(record, sort_keys=True) + '\n')
        handle.flush()
        os.fsync(handle.fileno())


def write_json(path: Path, data: Mapping, sort_keys: bool = True) -> None:
    """Write ``data`` as indented JSON, atomically (a ``.partial`` file, then a rename)."""
    partial = path.with_name(path.name + '.partial')
    partial.write_text(json.dumps(data, indent=2, sort_keys=sort_keys) + '\n', encoding='utf-8')
    partial.replace(path)


def write_settings(path: Path, wanted: Mapping, what: str,
                   keys: Optional[Iterable[str]] = None, ignore: Sequence[str] = (),
                   show_values: bool = False,
                   merge: Optional[Callable[[dict, Mapping], Mapping]] = None,
                   sort_keys: bool = True) -> None:
    """Write a run's settings file, or check a resumed run was started with the same ones.

    Args:
        path: the run's settings file (a JSON object).
        wanted: the settings of this run.
        what: the run's name in the error, e.g. 'an experiment'.
        keys: the settings that must be the same (default: every key of either, sorted).
        ignore: settings left out of the default ``keys``.
        show_values: also name the stored and the wanted values in the error.
        merge: (stored, wanted) -> what a resumed run writes (default: ``wanted``).
        sort_keys: write the keys sorted.

    Raises:
        ValueError: one of ``keys`` differs: the folder holds another run.

    """
    if path.is_file():
        stored = json.loads(path.read_text(encoding='utf-8'))
        if keys is None:
            keys = sorted(key for key in set(wanted) | set(stored) if key not in ignore)
        changed = [key for key in keys if stored.get(key) != wanted.get(key)]
        if changed:
            values = (f': {[stored.get(key) for key in changed]} there, '
                      f'{[wanted.get(key) for key in changed]} now') if show_values else ''
            raise ValueError(f'{path.parent} holds {what} with other settings '
                             f'({", ".join(changed)}{values}); use another --out')
        if merge is not None:
            wanted = merge(stored, wanted)
    write_json(path, wanted, sort_keys=sort_keys)


def read_records(path: PathLike) -> List[dict]:
    """Return the whole JSON lines of ``path`` (none if it is missing; a torn line is skipped)."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(encoding='utf-8').splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def run_batch(items: Sequence[Item], run: Callable[[Item], dict], key: Callable[[Item], str],
              results: Path, errors: Path, describe: Callable[[Item], dict],
              what: str, desc: str, log: Callable[[str], None],
              progress: bool = True) -> Tuple[int, int]:
    """Run ``items`` one by one, appending each result; return (run, failed).

    Args:
        items: the pending items.
        run: item -> its result record (appended to ``results``).
        key: item -> its identity (the records' ``key``).
        results: the results file.
        errors: the errors file; a failed item's line holds ``describe(item)``, its key, the
            error, its traceback and the time.
        describe: item -> fields of its error line.
        what: the item's name in log lines ('trial', 'rollout').
        desc: the progress bar's label.
        log: where failures are reported.
        progress: show the progress bar (stderr).

    """
    failed = 0
    bar = tqdm(items, unit=what, desc=desc, disable=not progress, file=sys.stderr)
    for item in bar:
        name = key(item)
        bar.set_postfix_str(name, refresh=False)
        try:
            record = run(item)
        except Exception as error:  # noqa: B902 - one bad item must not stop the batch
            failed += 1
            log(f'{what} {name} failed: {type(error).__name__}: {error}')
            append_record(errors, {**describe(item), 'key': name,
                                   'error': f'{type(error).__name__}: {error}',
                                   'traceback': traceback.format_exc(), 'time': time.time()})
            continue
        append_record(results, record)
    bar.close()
    return len(items), failed
