"""The improvement experiment's report as markdown and as a plot (from ``report.json``)."""

from pathlib import Path
from typing import Mapping, Optional, Union

ARMS = ('before', 'after', 'after_unfiltered')
"""The evaluations of the report: the base policy, fine-tuned on kept / on all rollouts."""


def _cell(detail: Optional[Mapping]) -> str:
    if detail is None or detail['rate'] is None:
        return '-'
    low, high = detail['ci95']
    return f'{detail["rate"]:.2f} ({low:.2f}-{high:.2f}), {detail["successes"]}/{detail["n"]}'


def _p(test: Optional[Mapping]) -> str:
    return '-' if test is None else f'{test["p_value"]:.3g}'


def markdown_experiment(report: Mapping) -> str:
    """Return the experiment's report as markdown (table, stages, how to reproduce)."""
    simulated = report['config'].get('imagination') == 'simulator'
    lines = ['# Policy improvement in imagination: before / after', '']
    if simulated:
        lines += ['**Control run: the rollouts ran in the simulator, not in the world model** '
                  '(what a perfect world model would give; it uses simulator data, so it is '
                  'not a result of the method).', '']
    lines += ['Success rates in the simulator (ground truth) with 95 % Wilson intervals; '
              f'p: {report["significance_test"]}, against before.', '',
              '| task | role | before | after | p | after (unfiltered) | p | kept / imagined |',
              '|---|---|---|---|---|---|---|---|']
    for task, entry in report['tasks'].items():
        kept = (f'{entry["kept"]} / {entry["imagined"]}' if 'kept' in entry else '-')
        lines.append(
            f'| {task} | {entry["role"]} | {_cell(entry["before_detail"])} | '
            f'{_cell(entry["after_detail"])} | {_p(entry["tests"]["after_vs_before"])} | '
            f'{_cell(entry["after_unfiltered_detail"])} | '
            f'{_p(entry["tests"]["after_unfiltered_vs_before"])} | {kept} |')
    for arm in ('after', 'after_unfiltered'):
        if report[f'{arm}_reason']:
            lines += ['', f'**No {arm.replace("_", " ")}**: {report[f"{arm}_reason"]}.']
    loop = report['loop']
    if loop is not None:
        rejected = ', '.join(f'{reason}: {count}' for reason, count in loop['rejected'].items())
        lines += ['', '## Imagination', '',
                  f'{loop["tried"]} rollouts tried, {loop["judged"]} judged '
                  f'({loop["human_labels"]} by a person), {loop["errors"]} failed; '
                  f'**{loop["kept"]} kept**. Rejected: {rejected or "none"}. '
                  'Details: `imagine/report.md`.']
    seeds = report['seeds']
    lines += ['', '## Stages', '',
              f'- before: the base policy, seeds {seeds["before"][0]}..{seeds["before"][1]} '
              '(`before/`)',
              f'- imagine: scenes {seeds["imagine"][0]}..{seeds["imagine"][1]} (`imagine/`)',
              f'- datasets: {report["datasets"]["kept"]} kept rollouts (`dataset_kept/`), '
              f'{report["datasets"]["unfiltered"]} unfiltered (`dataset_unfiltered/`)',
              f'- after: the fine-tuned policies, fresh seeds {seeds["after"][0]}..'
              f'{seeds["after"][1]} (`after/`, `after_unfiltered/`)', '',
              '![improvement](improvement.png)', '', '## Reproduce', '',
              'Rerunning the command resumes the experiment and skips the finished stages '
              '(all settings: `experiment.json`):', '', '```', report['command'], '```']
    if report['command_omits']:
        lines += ['', 'The command does not carry these settings of `experiment.json` (set '
                  'them through `ExperimentConfig` in Python): '
                  + ', '.join(f'`{name}`' for name in report['command_omits']) + '.']
    return '\n'.join(lines) + '\n'


def improvement_plot(report: Mapping, path: Union[str, Path]) -> Path:
    """Draw before / after / after-unfiltered success per task with 95 % intervals (PNG)."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot

    tasks = list(report['tasks'])
    labels = {'before': 'before', 'after': 'after (kept)',
              'after_unfiltered': 'after (unfiltered)'}
    colours = {'before': '#7f7f7f', 'after': '#2ca02c', 'after_unfiltered': '#ff7f0e'}
    width = 0.27
    labelled = set()
    figure, axes = pyplot.subplots(figsize=(max(4.5, 1.8 * len(tasks) + 1.5), 4.0), dpi=120)
    for number, arm in enumerate(ARMS):
        for index, task in enumerate(tasks):
            detail = report['tasks'][task][f'{arm}_detail']
            x = index + (number - 1) * width
            if detail is None or detail['rate'] is None:
                axes.text(x, 0.02, 'n/a', ha='center', va='bottom', fontsize=7, rotation=90)
                continue
            rate, (low, high) = detail['rate'], detail['ci95']
            axes.bar(x, rate, width, color=colours[arm],
                     label=None if arm in labelled else labels[arm])
            labelled.add(arm)
            axes.errorbar(x, rate, yerr=[[rate - low], [high - rate]], color='black',
                          capsize=3, linewidth=1)
            axes.text(x, min(high + 0.01, 0.98), f'{detail["successes"]}/{detail["n"]}',
                      ha='center', va='bottom', fontsize=7)
    axes.set_xticks(range(len(tasks)))
    axes.set_xticklabels([f'{task}\n({report["tasks"][task]["role"]})' for task in tasks],
                         fontsize=8)
    axes.set_ylim(0.0, 1.05)
    axes.set_ylabel('success rate (simulator)')
    axes.set_title('policy improvement in imagination (95 % Wilson intervals)', fontsize=9)
    axes.legend(fontsize=7, loc='upper left')
    axes.grid(axis='y', alpha=0.3)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path)
    pyplot.close(figure)
    return path
