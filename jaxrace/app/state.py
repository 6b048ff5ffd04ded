"""What every route of the app shares: :class:`Studio` (the workspace, the base config, the
loaded tracks, the jobs and the event bus) and the settings the page may change."""
from __future__ import annotations

import re
from pathlib import Path

from jaxrace.app import studio as st
from jaxrace.app.jobs import EventBus, JobManager, auto_block
from jaxrace.app.studio import AppError, TrackSlot

#: Settings the page may change, per config section (validated by ``config.from_dict``).
PAGE_SETTINGS = {"optimizer": ("n_control", "n_samples", "generations", "polish_steps", "block",
                               "seed", "init", "popsize"),
                 "adapt": ("laps", "generations_per_lap", "polish_steps", "explore")}


class Studio:
    """Everything the routes share: workspace, base config, tracks, jobs, events."""

    def __init__(self, workspace, config=None, max_upload: int = st.MAX_UPLOAD_BYTES):
        from jaxrace.config import Config

        self.workspace = st.Workspace(workspace)
        self.config = config or Config()
        self.max_upload = int(max_upload)
        self.bus = EventBus()
        self.jobs = JobManager(self.workspace, self.bus)
        self.slots: dict[str, TrackSlot] = {}
        self.closing = False

    # -- tracks
    def slot(self, slot_id: str) -> TrackSlot:
        slot = self.slots.get(str(slot_id))
        if slot is None:
            raise AppError(f"no track {str(slot_id)[:80]!r} loaded", status=404)
        return slot

    def add_builtin(self, name: str) -> TrackSlot:
        from jaxrace.track import builtin_names

        if name not in builtin_names():
            raise AppError(f"unknown built-in track {str(name)[:80]!r}; available: "
                           f"{', '.join(builtin_names())}")
        slot = self.slots.get(name)
        if slot is None:
            slot = TrackSlot(id=name, kind="builtin", label=f"{name} (built-in)")
            slot.load()
            self.slots[name] = slot
        return slot

    def add_file(self, path, reverse: bool = False, start=None) -> TrackSlot:
        """A track file named on the command line (the operator's path, used in place)."""
        path = Path(path)
        kind = "csv" if path.suffix.lower() == ".csv" else "map"
        base = re.sub(r"[^A-Za-z0-9_-]", "_", path.stem)[:40] or "track"
        sid, k = f"file-{base}", 1
        while sid in self.slots:
            k += 1
            sid = f"file-{base}-{k}"
        slot = TrackSlot(id=sid, kind=kind, label=f"{path.name} (file)", path=path)
        slot.load(reverse, start)
        self.slots[sid] = slot
        return slot

    def notify_track(self, slot: TrackSlot) -> None:
        self.bus.publish("track", {"track": slot.id, "slot": slot.to_json(geometry=False)})

    # -- configs
    def job_config(self, settings, kind: str, n_control: int | None = None):
        """The base config with the page's settings (whitelisted keys, ``config.from_dict``)."""
        from jaxrace import config as config_mod
        from jaxrace.problem import loop_config

        overrides = page_overrides(settings)
        if n_control is not None:
            overrides.setdefault("optimizer", {})["n_control"] = int(n_control)
        config = config_mod.from_dict(overrides, "the page's settings", base=self.config)
        if kind == "adapt":
            config = loop_config(config)
        if "block" not in overrides.get("optimizer", {}):
            from jaxrace.cmaes import default_popsize

            o = config.optimizer
            pop = o.popsize or default_popsize(4 * o.n_control)
            block = auto_block(pop, o.n_samples, max(o.block, 1))
            config = config_mod.from_dict({"optimizer": {"block": block}}, "the app", base=config)
        return config

    def defaults(self) -> dict:
        o, a = self.config.optimizer, self.config.adapt
        return {"optimizer": {"n_control": o.n_control, "n_samples": o.n_samples,
                              "generations": o.generations, "polish_steps": o.polish_steps,
                              "block": "auto", "seed": o.seed},
                "adapt": {"laps": a.laps, "generations_per_lap": a.generations_per_lap,
                          "polish_steps": a.polish_steps, "scenario": a.scenario}}

    def close(self) -> None:
        self.closing = True
        self.jobs.close()


def page_overrides(settings) -> dict:
    """The page's settings as config overrides {section: {key: value}}: only the keys of
    ``PAGE_SETTINGS`` (AppError otherwise); empty, None and "auto" values are left out."""
    settings = settings or {}
    if not isinstance(settings, dict):
        raise AppError("settings must be an object {section: {key: value}}")
    overrides = {}
    for section, values in settings.items():
        if section not in PAGE_SETTINGS:
            raise AppError(f"settings: section {str(section)[:40]!r} cannot be set from the "
                           f"page (only {', '.join(PAGE_SETTINGS)})")
        if not isinstance(values, dict):
            raise AppError(f"settings.{section} must be an object")
        for key, value in values.items():
            if key not in PAGE_SETTINGS[section]:
                raise AppError(f"settings.{section}.{str(key)[:40]}: not a page setting "
                               f"(use --set on the command line)")
            if value is None or value == "" or value == "auto":
                continue
            overrides.setdefault(section, {})[key] = value
    return overrides
