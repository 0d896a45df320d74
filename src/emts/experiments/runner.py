"""``emts experiment run``: train a grid's unfinished cells, one ``emts train`` process per cell.

A process per cell because MetaDrive is one engine per process and a cell must be stoppable
at any moment: at the time limit the runner sends the trainer SIGTERM, which it treats as
Ctrl-C (write a checkpoint, close its workers, exit); a trainer still alive after
``grace_s`` is killed and resumes from its previous checkpoint next time. The trainer gets
SIGTERM too if the runner itself dies (Linux PR_SET_PDEATHSIG), so no orphan keeps training.

The trainer itself keeps ``RUN/best/``, the network of its best evaluation so far, which
``emts experiment ship`` puts in the package. While a cell trains the runner watches its
checkpoints: every new checkpoint re-exports the cell's results, so the committed curve of a
partial cell is never older than its last checkpoint (a machine can be replaced in the middle of
a cell, before the runner's own end).
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from emts.errors import UserError
from emts.experiments.export import export_cell, first_free, supersede_results
from emts.experiments.grid import Cell, Grid, cell_yaml, config_json, final_env, train_config
from emts.experiments.state import Layout, cell_state, checkpoint_state, final_path
from emts.training.best import BEST_DIR
from emts.utils.io import atomic_write_json, atomic_write_text

POLL_S = 1.0  # s between looks at the trainer: its checkpoints, the deadline


@dataclass(frozen=True)
class CellOutcome:
    cell: Cell
    outcome: str  # done | stopped | failed | blocked | skipped
    env_steps: int
    note: str = ""


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _latest_checkpoint_name(run_dir: Path) -> str | None:
    from emts.training.checkpoint import latest_checkpoint

    try:
        ckpt = latest_checkpoint(run_dir)
    except (UserError, OSError):
        return None
    return None if ckpt is None else ckpt.name


def _checkpoint_words(st) -> str:
    """What a cell's run directory holds, for messages: "no checkpoint" or "a checkpoint at N"."""
    return "no checkpoint" if st.checkpoint_env_steps < 0 else f"a checkpoint at {st.checkpoint_env_steps}"


def train_command(cell: Cell, run_dir: Path, resume: bool) -> list[str]:
    base = [sys.executable, "-m", "emts.cli", "train"]
    if resume:
        return base + ["--resume", str(run_dir), "--env-steps", str(cell.env_steps)]
    return base + ["--config", str(run_dir / "cell.yaml"), "--out", str(run_dir)]


class Runner:
    def __init__(self, grid: Grid, layout: Layout, deadline: float | None, grace_s: float = 600.0, log=None,
                 start_partial: bool = False, rerun_changed: bool = False, retrain_lost: bool = False):
        self.grid = grid
        self.start_partial = start_partial  # start cells that cannot finish by the deadline
        self.rerun_changed = rerun_changed  # retrain cells whose committed run the grid now configures differently
        self.retrain_lost = retrain_lost  # retrain done cells whose checkpoints this machine lacks (to continue them)
        self.layout = layout
        self.deadline = deadline
        self.grace_s = grace_s
        self.log = log or (lambda msg: sys.stderr.write(msg + "\n"))
        self._terminated = False

    def time_left(self) -> float:
        return float("inf") if self.deadline is None else self.deadline - time.time()

    def run(self, cells: list[Cell]) -> list[CellOutcome]:
        old = signal.getsignal(signal.SIGTERM)

        def on_term(signum, frame):
            self._terminated = True
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, on_term)
        try:
            return self._run(cells)
        finally:
            signal.signal(signal.SIGTERM, old)

    def _run(self, cells: list[Cell]) -> list[CellOutcome]:
        states = {c.id: cell_state(c, self.layout, config_json(train_config(c))) for c in cells}
        if self.rerun_changed:
            for c in cells:
                if states[c.id].config_changed:
                    changed = states[c.id].config_changed
                    self._set_aside(c, f"the grid now sets {', '.join(changed[:3])}{' ...' if len(changed) > 3 else ''} "
                                       "differently")
                    states[c.id] = cell_state(c, self.layout, config_json(train_config(c)))
        if self.retrain_lost:
            for c in cells:
                st = states[c.id]
                if st.state == "done" and st.checkpoint_env_steps < c.env_steps:
                    self._set_aside(c, f"its run on this machine has {_checkpoint_words(st)}, not its {c.env_steps} env steps")
                    states[c.id] = cell_state(c, self.layout, config_json(train_config(c)))
        # finish what was started first, then the missing cells in grid order (seed-major)
        todo = [c for c in cells if states[c.id].state == "partial"] + [c for c in cells if states[c.id].state == "missing"]
        done = [c for c in cells if states[c.id].state == "done"]
        outcomes = [CellOutcome(c, "done", states[c.id].env_steps, "already done") for c in done]
        self.log(f"grid {self.grid.name}: {len(cells)} cells selected, {len(done)} done, {len(todo)} to train"
                 + (f", time limit in {self.time_left() / 3600:.2f} h" if self.deadline is not None else ""))
        for cell in done:
            self.final_evaluations(cell, "[done]")
        for i, cell in enumerate(todo):
            if self.time_left() <= 0:
                left = len(todo) - i
                self.log(f"time limit reached; {left} cell{'s' if left != 1 else ''} left: run the same command again")
                outcomes += [CellOutcome(c, "skipped", states[c.id].env_steps, "time limit") for c in todo[i:]]
                break
            st = states[cell.id]
            if (not self.start_partial and st.checkpoint_env_steps < 0 and cell.hours is not None
                    and cell.hours * 3600.0 > self.time_left()):
                # a cell started from 0 must finish in this working period: runs/ may not outlive it
                note = f"needs about {cell.hours:g} h (hours_per_cell), {self.time_left() / 3600:.2f} h left"
                self.log(f"[{i + 1}/{len(todo)}] {cell.id}: not started: {note}")
                outcomes.append(CellOutcome(cell, "skipped", st.env_steps, note))
                continue
            if st.config_changed and st.checkpoint_env_steps >= 0:  # without checkpoints it starts from 0 anyway
                note = (f"the grid now sets {', '.join(st.config_changed[:3])}{' ...' if len(st.config_changed) > 3 else ''}"
                        f" differently from the run that started this cell; `--rerun-changed` trains it again "
                        f"from 0 (its results and run are kept aside)")
                self.log(f"[{i + 1}/{len(todo)}] {cell.id}: skipped: {note}")
                outcomes.append(CellOutcome(cell, "blocked", st.env_steps, note))
                continue
            outcomes.append(self._train_cell(cell, st, f"[{i + 1}/{len(todo)}]"))
        return outcomes

    def _set_aside(self, cell: Cell, why: str) -> None:
        """``--rerun-changed`` / ``--retrain-lost``: the cell's committed files to superseded/<k>/,
        its run directory (if any) to SEED.superseded<k>, so it trains again from 0 under the grid's
        present settings."""
        kept = supersede_results(cell, self.layout)
        run_dir = self.layout.run_dir(cell)
        run_note = "no run directory to move"
        if run_dir.exists():
            moved = first_free(lambda k: run_dir.with_name(f"{run_dir.name}.superseded{k}"))
            run_dir.rename(moved)
            run_note = f"run moved to {moved}"
        self.log(f"{cell.id}: {why}; training it again from 0 (results kept in {kept}, {run_note})")

    def _train_cell(self, cell: Cell, st, tag: str) -> CellOutcome:
        from emts.utils.run_info import git_commit

        if self.grid.parent is not None and st.checkpoint_env_steps < 0:
            # the parent's run first: without it the committed curve stays where it is
            why_not = self._copy_parent_run(cell, tag)
            if why_not:
                self.log(f"{tag} {cell.id}: not started: {why_not}")
                return CellOutcome(cell, "blocked", max(st.env_steps, 0), why_not)
            if st.committed_env_steps >= 0:
                kept = supersede_results(cell, self.layout)
                self.log(f"{tag} {cell.id}: its checkpoints are gone (runs/ was replaced); continuing it again "
                         f"(the committed curve reached {st.committed_env_steps}; kept in {kept})")
            st = cell_state(cell, self.layout)
        run_dir = self.layout.run_dir(cell)
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "cell.yaml", cell_yaml(cell))
        resume = st.checkpoint_env_steps >= 0
        if not resume:  # nothing to continue: a fresh run (emts train rewrites config.json and the logs)
            shutil.rmtree(run_dir / BEST_DIR, ignore_errors=True)
        start_steps = max(st.checkpoint_env_steps, 0)
        if st.checkpoint_env_steps >= cell.env_steps and st.checkpoint_evaluated:  # trained, not exported yet
            export_cell(cell, self.layout)
            self.log(f"{tag} {cell.id}: trained before; exported its results")
            self.final_evaluations(cell, tag)
            return CellOutcome(cell, "done", st.checkpoint_env_steps, "exported")
        # at the budget but stopped before its last evaluation: the trainer resumes into that evaluation
        if resume:
            self.log(f"{tag} {cell.id}: resuming at {start_steps} of {cell.env_steps} env steps")
        elif st.committed_env_steps >= 0:
            kept = supersede_results(cell, self.layout)
            self.log(f"{tag} {cell.id}: its checkpoints are gone (runs/ was replaced); training it again from 0 "
                     f"(the committed curve reached {st.committed_env_steps}; kept in {kept})")
        else:
            self.log(f"{tag} {cell.id}: training 0 -> {cell.env_steps} env steps")
        if not self.ensure_demonstrations(cell, tag):
            return CellOutcome(cell, "stopped" if self.time_left() <= 0 else "failed", start_steps,
                               "its demonstrations are not recorded yet")
        started = time.time()
        cmd = train_command(cell, run_dir, resume)
        rc, why = self._supervise(cmd, run_dir, on_checkpoint=lambda: export_cell(cell, self.layout))
        after = cell_state(cell, self.layout)
        session = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)), "wall_s": round(time.time() - started, 1),
                   "from_env_steps": start_steps, "to_env_steps": after.checkpoint_env_steps, "exit_code": rc,
                   "stopped_by": why, "git_commit": git_commit()}
        export_cell(cell, self.layout, session)
        steps = max(after.checkpoint_env_steps, 0)
        if rc == 0 and steps >= cell.env_steps:
            self.log(f"{tag} {cell.id}: done at {steps} env steps")
            self.final_evaluations(cell, tag)
            return CellOutcome(cell, "done", steps)
        if why in ("time limit", "interrupted"):
            self.log(f"{tag} {cell.id}: stopped ({why}) at {steps} env steps; it resumes from there")
            if why == "interrupted":
                raise KeyboardInterrupt
            return CellOutcome(cell, "stopped", steps, why)
        self.log(f"{tag} {cell.id}: training failed (exit code {rc}); see the error above; its run is in {run_dir}")
        return CellOutcome(cell, "failed", steps, f"exit code {rc}")

    def _copy_parent_run(self, cell: Cell, tag: str) -> str:
        """A continued grid's cell starts as a copy of its parent cell's finished run (checkpoints,
        replay, best network, logs; not its final evaluations), which the trainer then resumes.
        Returns why it cannot ('' once copied); the parent's run is only read."""
        parent, pcell = self.grid.parent, self.grid.parent_cell(cell)
        playout = self.layout.sibling(parent.name)
        pst = cell_state(pcell, playout, config_json(train_config(pcell)))
        redo = f"`emts experiment run {parent.source} --cells {pcell.id}"
        if pst.config_changed:
            return (f"it continues cell {pcell.id} of grid {parent.name}, whose run that grid now configures differently "
                    f"({', '.join(pst.config_changed[:3])}); train it again there first ({redo} --rerun-changed`)")
        if pst.checkpoint_env_steps < pcell.env_steps:
            have = _checkpoint_words(pst)
            again = " --retrain-lost" if pst.state == "done" else ""
            return (f"it continues cell {pcell.id} of grid {parent.name}, whose run in {playout.run_dir(pcell)} has "
                    f"{have}, not its finished {pcell.env_steps} env steps; train it there first ({redo}{again}`)")
        src, dst = playout.run_dir(pcell), self.layout.run_dir(cell)
        tmp = dst.with_name(dst.name + ".copying")
        shutil.rmtree(tmp, ignore_errors=True)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("final_*", "cell.yaml"), symlinks=True)
        if dst.exists():  # no checkpoint in it (else it would resume): an attempt that never trained
            shutil.rmtree(dst)
        tmp.rename(dst)  # whole or not at all
        self.log(f"{tag} {cell.id}: continues cell {pcell.id} of grid {parent.name} at {pst.checkpoint_env_steps} "
                 f"env steps (its run copied from {src})")
        return ""

    def ensure_demonstrations(self, cell: Cell, tag: str) -> bool:
        """A cell with ``demonstrations: {expert, episodes}`` (EfficientImitate) needs a complete
        dataset of its scenario recorded under its protocol in runs/experts/data/: if none is
        there (and the config names none), record it with ``emts experts collect`` (resumable)
        into runs/experts/data/EXPERT-PROTOCOL/SCENARIO. False if it did not finish."""
        from emts.experts.dataset import DEMO_ROOT, recorded_datasets
        from emts.training.scenarios import scenario_of

        if cell.demonstrations is None:
            return True
        cfg = train_config(cell)
        if scenario_of(cfg).has_demonstrations or cfg.imitation.data:
            return True
        protocol = cfg.env.protocol
        if recorded_datasets(cell.scenario, protocol):
            return True
        expert, episodes = cell.demonstrations
        out = DEMO_ROOT / f"{expert}-{protocol}" / cell.scenario
        self.log(f"{tag} {cell.id}: recording {episodes} {expert} demonstrations ({protocol} protocol) into {out}")
        rc, why = self._supervise([sys.executable, "-m", "emts.cli", "experts", "collect", "--expert", expert,
                                   "--scenario", cell.scenario, "--env.protocol", protocol, "--episodes",
                                   str(episodes), "--workers", str(cfg.eval.workers), "--out", str(out)],
                                  self.layout.run_dir(cell))
        if why == "interrupted":
            raise KeyboardInterrupt
        if rc != 0 or not recorded_datasets(cell.scenario, protocol):
            self.log(f"{tag} {cell.id}: recording its demonstrations did not finish ({why}); it resumes next time")
            return False
        return True

    def final_evaluations(self, cell: Cell, tag: str) -> None:
        """Evaluate a finished cell's last network on the grid's final-evaluation envs (``emts
        evaluate`` in a process, under the same time limit); results/.../final_<name>.json."""
        import yaml

        names = [n for n in self.grid.final_evaluations if not final_path(self.layout, cell, n).is_file()]
        if not names or self.time_left() <= 0:
            return
        run_dir = self.layout.run_dir(cell)
        st = checkpoint_state(run_dir)
        if st is None or st["counters"]["env_steps"] < cell.env_steps:
            self.log(f"{tag} {cell.id}: final evaluation {', '.join(names)} needs the cell's last checkpoint, which is "
                     "not on this machine")
            return
        cfg = train_config(cell)
        for name in names:
            if self.time_left() <= 0:
                return
            out = run_dir / f"final_{name}"
            atomic_write_text(out / "env.yaml", yaml.safe_dump({"env": config_json(final_env(self.grid, cell, name, cfg))}))
            self.log(f"{tag} {cell.id}: final evaluation {name} ({cfg.eval.episodes} episodes)")
            rc, why = self._supervise([sys.executable, "-m", "emts.cli", "evaluate", "--scenario", cell.scenario,
                                       "--policy", str(run_dir), "--episodes", str(cfg.eval.episodes), "--workers",
                                       str(cfg.eval.workers), "--config", str(out / "env.yaml"), "--out", str(out)],
                                      run_dir)
            if rc != 0 or not (out / "evaluation.json").is_file():
                self.log(f"{tag} {cell.id}: final evaluation {name} did not finish ({why}); it runs next time")
                if why == "interrupted":
                    raise KeyboardInterrupt
                return
            ev = json.loads((out / "evaluation.json").read_text())
            atomic_write_json(final_path(self.layout, cell, name), {
                "name": name, "cell": cell.id, "env_steps": int(st["counters"]["env_steps"]),
                "env": yaml.safe_load((out / "env.yaml").read_text())["env"], "summary": ev["summary"],
                "episodes": ev.get("episodes", [])})

    def _supervise(self, cmd: list[str], run_dir: Path, on_checkpoint=None) -> tuple[int, str]:
        """Run one trainer; SIGTERM it at the deadline (it checkpoints), SIGKILL after the grace period.
        ``on_checkpoint()`` runs after each new checkpoint the trainer writes."""
        kw = {"preexec_fn": _die_with_parent} if sys.platform.startswith("linux") else {}
        proc = subprocess.Popen(cmd, **kw)
        why, term_at = "", None
        seen = _latest_checkpoint_name(run_dir)
        try:
            while True:
                try:
                    rc = proc.wait(timeout=POLL_S)
                    return rc, why or ("finished" if rc == 0 else "failed")
                except subprocess.TimeoutExpired:
                    pass
                latest = _latest_checkpoint_name(run_dir)
                if on_checkpoint is not None and latest != seen:
                    seen = latest
                    try:
                        on_checkpoint()
                    except (OSError, ValueError, UserError):  # pruned or half-read meanwhile: the next checkpoint retries
                        seen = None
                if term_at is None and self.time_left() <= 0:
                    why, term_at = "time limit", time.time()
                    self.log("emts experiment: time limit reached; asking the trainer to checkpoint and stop")
                    proc.send_signal(signal.SIGTERM)
                elif term_at is not None and time.time() - term_at > self.grace_s:
                    proc.kill()
        except KeyboardInterrupt:
            # Ctrl-C reached the trainer too (same process group); a SIGTERM to the runner is passed on
            if self._terminated:
                proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=self.grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
            return rc, "interrupted"
