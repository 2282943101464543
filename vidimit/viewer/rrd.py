"""Reading a recording back: what an .rrd holds (entities, rows, time ranges, the stored blueprint), for
`vidimit inspect --summary` and the tests."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from vidimit.errors import InputError


@dataclass
class EntitySummary:
    rows: int = 0  # temporal rows
    static_rows: int = 0
    timelines: dict[str, tuple[int, int]] | None = None  # sequence timeline -> (first, last)
    components: dict[str, int] | None = None  # component ("Points2D:positions") -> rows with >= 1 instance


@dataclass
class RrdSummary:
    path: Path
    n_bytes: int
    recording_ids: list[str]
    blueprint_views: list[str]  # display names of the views in the stored blueprint
    has_footer: bool
    entities: dict[str, EntitySummary]
    log_time_s: float  # wall-clock span over which the rows were logged

    def rows(self, entity: str) -> int:
        e = self.entities.get(entity if entity.startswith("/") else f"/{entity}")
        return e.rows if e else 0


def read_rrd_summary(path: str | os.PathLike[str]) -> RrdSummary:
    """What an .rrd holds: entities, temporal rows, time ranges, the stored blueprint. InputError when the file
    is missing, not an .rrd, or cut off mid-message (an interrupted run keeps what was flushed, but no footer)."""
    import warnings

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such recording (write one with `vidimit learn ... --rerun save`)")
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            reader = RrdReader(p)
            recordings = reader.recordings()
            blueprints = reader.blueprints()
        except (RuntimeError, ValueError, OSError) as e:
            why = str(e).splitlines()[0].replace(f"Failed to read RRD file at {p}: ", "")
            raise InputError(f"{p}: not a readable rerun recording ({why})") from None
    has_footer = not any("no footer" in str(w.message) for w in caught)
    if not recordings:
        raise InputError(f"{p}: holds no recording (only {len(blueprints)} blueprint(s))")

    entities: dict[str, EntitySummary] = {}
    t_lo, t_hi = None, None
    try:
        for chunk in reader.stream(store=recordings[0]):
            e = entities.setdefault(chunk.entity_path, EntitySummary(timelines={}, components={}))
            if chunk.is_static:
                e.static_rows += chunk.num_rows
                continue
            e.rows += chunk.num_rows
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if ":" in name and name not in chunk.timeline_names:
                    col = batch.column(name)
                    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
                        n = int(pc.sum(pc.greater(pc.list_value_length(col), 0)).as_py() or 0)
                    else:
                        n = len(col) - col.null_count
                    e.components[name] = e.components.get(name, 0) + n
            for tl in chunk.timeline_names:
                col = batch.column(tl)
                if tl == "log_time":
                    vals = col.cast("int64").to_numpy(zero_copy_only=False)
                    lo, hi = int(vals.min()), int(vals.max())
                    t_lo = lo if t_lo is None else min(t_lo, lo)
                    t_hi = hi if t_hi is None else max(t_hi, hi)
                    continue
                vals = col.to_numpy(zero_copy_only=False)
                lo, hi = int(vals.min()), int(vals.max())
                old = e.timelines.get(tl)
                e.timelines[tl] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
        views: list[str] = []
        if blueprints:
            for chunk in reader.stream(store=blueprints[0]):
                batch = chunk.to_record_batch()
                for col in ("ViewBlueprint:display_name", "ContainerBlueprint:display_name"):
                    if col in batch.schema.names:
                        views += [str(v[0] if isinstance(v, list) else v)
                                  for v in batch.column(col).to_pylist() if v]
    except (RuntimeError, ValueError, OSError) as e:
        raise InputError(f"{p}: recording is corrupt or cut off ({str(e).splitlines()[0]})") from None
    return RrdSummary(
        path=p, n_bytes=p.stat().st_size, recording_ids=[r.recording_id for r in recordings],
        blueprint_views=sorted(views), has_footer=has_footer, entities=dict(sorted(entities.items())),
        log_time_s=((t_hi - t_lo) / 1e9) if t_lo is not None and t_hi is not None else 0.0,
    )
