"""Resume and oracle bookkeeping of the sweep driver (``jaxrace.sweep.runner``), as a mixin."""
from __future__ import annotations

import json

from jaxrace import checkpoint
from jaxrace.sweep import engine
from jaxrace.sweep.oracle import identity as oracle_identity
from jaxrace.sweep.plan import group_identity, static_identity
from jaxrace.sweep.spec import SweepError


class ResumeMixin:
    """``_Driver``'s methods that read a previous run's files and cache the oracles."""

    # -- resume

    def load_resume(self) -> None:
        """Keep what the previous run of this folder finished: statics, group checkpoints,
        oracles and the exports of finished tracks."""
        run = self.run
        prev = run.previous_files()
        for rel in prev:
            if rel.startswith(("static/", "checkpoints/", "oracle/")):
                run.keep(rel)
        for t, plan in enumerate(self.plans):
            self._load_plan(t, plan, prev)

    def _load_plan(self, t: int, plan, prev) -> None:
        run = self.run
        for label, _ in plan.statics:
            path = run.file(f"static/{plan.name}/{label}.npz")
            if checkpoint.exists(path):
                arrays, _ = checkpoint.load(path, expect=static_identity(plan, label))
                self.statics[(t, label)] = arrays
                self.payloads[t]["statics"][label] = arrays
        for g in range(len(plan.groups)):
            path = run.file(f"checkpoints/{plan.name}/group{g}.npz")
            if not checkpoint.exists(path):
                continue
            arrays, _ = checkpoint.load(path, expect=group_identity(plan, g))
            n = int(arrays["rec_lap"].shape[0])
            if n > self.laps:
                raise SweepError(f"{path}: the checkpoint has {n} laps, more than the "
                                 f"{self.laps} asked for (resume with --laps {n} or more)")
            self.records[(t, g)] = {
                "fields": {k: [arrays[f"rec_{k}"][l] for l in range(n)] for k in engine.RECORD_FIELDS},
                "history": [arrays["rec_history"][l] for l in range(n)]}
            self.payloads[t]["groups"][g] = arrays
        marker = run.file(f"cells/{plan.name}/complete.json")
        if marker.is_file() and f"cells/{plan.name}/complete.json" in prev:
            try:
                info = json.loads(marker.read_text())
            except (OSError, ValueError):
                info = {}
            if info.get("laps") == self.laps and all(
                    len(self.records.get((t, g), {}).get("history", [])) == self.laps
                    for g in range(len(plan.groups))):
                for rel in prev:
                    if rel.startswith(f"cells/{plan.name}/"):
                        run.keep(rel)
                self.done_tracks.add(t)
        for s in plan.frictions:
            self._load_oracle(t, s)

    def _load_oracle(self, t: int, scenario: str) -> bool:
        plan = self.plans[t]
        path = self.run.file(f"oracle/{plan.name}/{scenario}.json")
        if not self.spec.oracle or not path.is_file():
            return False
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return False
        want = oracle_identity(plan.track, plan.frictions[scenario], plan.configs[0],
                               self.spec.oracle_step, self.spec.oracle_walls,
                               self.spec.oracle_margin)
        if checkpoint.identity_differences(data.get("identity", {}), want):
            return False
        self.oracles[(plan.name, scenario)] = data.get("lap_time_s")
        return True

    # -- oracle

    def oracle_jobs(self, t: int) -> list:
        """(scenario, args) of the oracles of track ``t`` still to solve."""
        if not self.spec.oracle:
            return []
        plan = self.plans[t]
        return [(s, (plan.track, plan.frictions[s], plan.configs[0], self.spec.oracle_step,
                     self.spec.oracle_walls, self.spec.oracle_margin))
                for s in plan.frictions if (plan.name, s) not in self.oracles]

    def oracle_done(self, t: int, scenario: str, result: dict) -> None:
        plan = self.plans[t]
        self.oracles[(plan.name, scenario)] = result.get("lap_time_s")
        if result.get("lap_time_s") is None:
            self.failures.append(f"oracle {plan.name}/{scenario}: {result.get('error')}")
            return  # a failed solve is not cached: a resumed sweep tries again
        ident = oracle_identity(plan.track, plan.frictions[scenario], plan.configs[0],
                                self.spec.oracle_step, self.spec.oracle_walls,
                                self.spec.oracle_margin)
        self.run.write_json(f"oracle/{plan.name}/{scenario}.json", {**result, "identity": ident})
