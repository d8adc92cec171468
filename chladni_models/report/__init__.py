"""The report of a training run: one self-contained HTML page a scientist reads, its figures and ``metrics.json``.

The page opens with what was learnt and how good it is, in words and numbers (success rate with its 95 % Wilson
interval, median plays, the ratio to the DP optimum), warns when training diverged, and then shows:

1. the learnt policy against the reference controllers (random, greedy, DP) as a table;
2. learning: delta_Q (the paper's Fig. 4b), the 60-play return of the greedy policy during training (Fig. 4c)
   and its success rate and plays to target, with the greedy and DP controllers drawn for comparison;
3. greedy trajectories of the policy after several episodes and of the final policy (Fig. 5), beside the greedy
   and DP controllers, from the task's start;
4. Q-value maps of one note after several episodes on one shared colour scale (Fig. 4a);
5. the DP optimum: expected plays to the target from every point of the plate;
6. the plate model's fields (Fig. 7) and, with a truth, how well the model fits it;
7. provenance: the report's command, version and date, the run, the plate models and their sources with
   sha256, back to the recording.

Figures are numbered after the lab's paper (:data:`PAPER`). A section that cannot be drawn (Q and DP maps for
several particles, Q maps without snapshots, the fit without a truth) is replaced by a note saying why. The
numbers are those of ``chladni evaluate``: the evaluation document is given (:func:`write_report`'s
``evaluation``) or made with :func:`~chladni_models.runs.evaluation.evaluate_run`'s defaults. Images are PNGs in the
report folder, embedded in ``index.html`` as base64, so the page opens on its own; the folder is built aside and
swapped in only when complete.

The report is a subpackage of four modules, read in this order: :mod:`.inputs` (what it reads, checked first,
and the conventions the parts share), :mod:`.figures`, :mod:`.page` (words, tables, provenance, HTML) and
:mod:`.writer` (:func:`write_report`). What the page shows, section by section, is in ``docs/report.md``.
"""

from __future__ import annotations

from chladni_models.report.inputs import DIVERGENCE_FACTOR, PAPER
from chladni_models.report.writer import write_report

__all__ = ["DIVERGENCE_FACTOR", "PAPER", "write_report"]
