"""What a map directory holds, read from its manifest without loading the model (``nr-reloc info``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from nr_reloc.mapdir import FORMAT_VERSION, MapDirectory


def _disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def map_info(map_dir: str | os.PathLike | MapDirectory) -> dict[str, Any]:
    """A JSON-able description of a map.

    Keys: ``map_dir``, ``format_version``, ``nr_reloc_version``, ``disk_bytes``, ``sections`` (names present),
    and where the sections exist: ``source``, ``frames_fused``, ``intrinsics`` (list of fx, fy, cx, cy, width,
    height), ``scene_bounds_min`` / ``scene_bounds_max`` / ``scene_size_m`` (metres, map frame),
    ``scene_points``; ``tree`` (levels, branching, root box, nodes per depth); ``routing`` (preset, levels,
    training accuracy per level, training seconds, outlier labels); ``leaves`` (leaves, with modes,
    uninformative, modes); ``consistency`` (the manifest section as stored). Missing sections are absent.

    Raises:
        MapError: not a map directory, or a manifest of another format.
    """
    md = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir)
    sec = md.manifest["sections"]
    out: dict[str, Any] = {
        "map_dir": str(md.path),
        "format_version": md.manifest.get("format_version", FORMAT_VERSION),
        "nr_reloc_version": md.manifest.get("nr_reloc_version"),
        "disk_bytes": _disk_bytes(md.path),
        "sections": sorted(sec),
    }
    if "scene" in sec:
        s = sec["scene"]
        lo, hi = s.get("bounds_min"), s.get("bounds_max")
        out.update(source=s.get("source") or s.get("source_name"), frames_fused=s.get("n_frames_fused"),
                   intrinsics=s.get("intrinsics", []), scene_points=s.get("n_points"),
                   scene_bounds_min=lo, scene_bounds_max=hi)
        if lo and hi:
            out["scene_size_m"] = [round(float(b) - float(a), 3) for a, b in zip(lo, hi)]
    if "tree" in sec:
        t = sec["tree"]
        cfg = t.get("config", {})
        out["tree"] = {"levels": cfg.get("levels"), "branching": cfg.get("branching"), "root_box": cfg.get("root_box"),
                       "nodes": t.get("n_nodes"), "nodes_per_depth": t.get("nodes_per_depth")}
    if "routing" in sec:
        r = sec["routing"]
        out["routing"] = {"preset": r.get("preset"), "levels": len(r.get("levels", [])),
                          "training_accuracy": r.get("training_accuracy"), "train_seconds": r.get("train_seconds"),
                          "outlier_labels": r.get("outlier_labels")}
    if "leaves" in sec:
        lv = sec["leaves"]
        out["leaves"] = {"leaves": lv.get("n_leaves"), "with_modes": lv.get("n_leaves_with_modes"),
                         "uninformative": lv.get("n_uninformative"), "modes": lv.get("n_modes")}
    if "consistency" in sec:
        out["consistency"] = sec["consistency"]
    return out


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x, digits) for x in v) + "]"
    return str(v)


def format_map_info(info: dict[str, Any]) -> str:
    """The human-readable form of :func:`map_info`."""
    lines = [f"map {info['map_dir']}  (format {info['format_version']}, nr_reloc {info['nr_reloc_version']}, "
             f"{info['disk_bytes'] / 2**20:.1f} MiB on disk)"]
    missing = [s for s in ("scene", "tree", "routing", "leaves") if s not in info["sections"]]
    if missing:
        lines.append(f"  incomplete: no {', '.join(missing)} section (run `nr-reloc map --stages {' '.join(missing)}`)")
    if "source" in info:
        lines.append(f"  source        {info['source']}  ({info['frames_fused']} frames fused)")
        for k in info.get("intrinsics") or []:
            lines.append(f"  camera        fx {k['fx']:.2f}  fy {k['fy']:.2f}  cx {k['cx']:.2f}  cy {k['cy']:.2f}  "
                         f"{k['width']}x{k['height']}")
        if not info.get("intrinsics"):
            lines.append("  camera        not recorded (map built before intrinsics were stored)")
        if "scene_size_m" in info:
            lines.append(f"  scene         {info['scene_points']} points, size {_fmt(info['scene_size_m'], 2)} m, "
                         f"from {_fmt(info['scene_bounds_min'], 2)} to {_fmt(info['scene_bounds_max'], 2)}")
    if "tree" in info:
        t = info["tree"]
        lines.append(f"  tree          {t['levels']} levels x {t['branching']}-way, root box {t['root_box']}, "
                     f"{t['nodes']} nodes (per depth {t['nodes_per_depth']})")
    if "routing" in info:
        r = info["routing"]
        acc = _fmt(r["training_accuracy"] or [], 2)
        secs = r["train_seconds"]
        lines.append(f"  routing       preset {r['preset']}, {r['levels']} networks, training accuracy {acc}, "
                     f"{_fmt(secs, 0) if secs is not None else '?'} s, outlier labels {r['outlier_labels']}")
    if "leaves" in info:
        lv = info["leaves"]
        lines.append(f"  leaves        {lv['with_modes']} of {lv['leaves']} nodes with modes, {lv['modes']} modes, "
                     f"{lv['uninformative']} uninformative")
    if "consistency" in info:
        c = info["consistency"]
        pos = " / ".join(f"{100 * float(v):.1f}" for v in c.get("position_sigma_m") or [])
        rot = " / ".join(f"{float(v):.2f}" for v in c.get("rotation_sigma_deg") or [])
        bad = c.get("disagreeing") or []
        from nr_reloc.confidence import MapConsistency

        g = MapConsistency.from_dict(c).sigma_growth(0.5) if c.get("distance_model") else None
        lines.append(f"  consistency   {c.get('n_frames')} held-out frames: {pos} cm, {rot} deg RMS per axis"
                     + (f"; x{g[0]:.2f} / x{g[1]:.2f} at 0.5 m from the mapping cameras" if g else "")
                     + (f"; {len(bad)} disagree" if bad else ""))
        if c.get("stretch_position_sigma_m"):
            sp = " / ".join(f"{100 * float(v):.1f}" for v in c["stretch_position_sigma_m"])
            sr = " / ".join(f"{float(v):.2f}" for v in c["stretch_rotation_sigma_deg"])
            lines.append(f"                against the other stretches of the path ({c.get('stretch_frames')} frames): "
                         f"{sp} cm, {sr} deg")
    else:
        lines.append("  consistency   not recorded")
    return "\n".join(lines)
