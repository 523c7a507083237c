"""Shared pieces of ``nr-reloc eval`` and ``nr-reloc relocalize``: query frames, method construction
against a map or a map set."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from nr_reloc.config import ConfigError
from nr_reloc.errors import NrRelocError, UsageError

METHODS = ("nr", "baseline")


def parse_frames(spec: str | None, option: str = "--frames") -> list[int] | slice | None:
    """``--frames``: ``"600:1000:10"`` (a slice of positions), ``"600,610,625"`` (a list) or ``"42"``.

    Raises:
        UsageError: not of that form, or a zero step.
    """
    if spec is None or spec == "":
        return None
    s = spec.strip()
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) > 3:
                raise ValueError
            nums = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
            sel = slice(*nums)
        else:
            sel = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{option} {spec!r}: expected START:STOP[:STEP] or a comma-separated list of frame positions") from None
    if isinstance(sel, slice) and sel.step == 0:
        raise UsageError(f"{option} {spec!r}: the step must not be 0")
    if isinstance(sel, list) and not sel:
        raise UsageError(f"{option} {spec!r} names no frame position")
    return sel


def open_query(sequence: str | None, bag: str | None, frames: str | None, options: dict | None = None):
    """The query FrameSequence: a dataset directory (any layout ``open_sequence`` reads) or a bag,
    restricted to the ``--frames`` positions; ``options`` are open_sequence keywords
    (:func:`nr_reloc.cli._sequence_args.sequence_options`)."""
    from nr_reloc.datasets import select_positions

    options = dict(options or {})
    if (sequence is None) == (bag is None):
        raise UsageError("give the query frames either as QUERY_SEQUENCE or with --bag BAG (exactly one)")
    sel = parse_frames(frames)
    if bag is not None:
        from nr_reloc.datasets import detect_layout

        if detect_layout(bag) != "bag":
            raise UsageError(f"--bag {bag}: not a rosbag2 bag directory (metadata.yaml is missing)")
        sequence = bag
    from nr_reloc.datasets import open_sequence

    full = open_sequence(sequence, **options)
    if sel is None:
        return full
    idx = select_positions(len(full), sel, f"--frames {frames} of {sequence}")
    return open_sequence(sequence, indices=idx, **options)


def _read_yaml(path: str | os.PathLike) -> dict:
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        from nr_reloc.config import yaml_error_line

        raise ConfigError(f"{p} is not valid YAML: {yaml_error_line(e)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of configuration keys at the top level")
    return data


def load_config(path: str | os.PathLike | None) -> tuple[Any, dict | None]:
    """(RelocalizerConfig, baseline section) from one YAML file.

    The file holds the pipeline's keys (config/relocalizer.yaml) and optionally a ``baseline:``
    section of :class:`~nr_reloc.baseline.BaselineConfig` keys, so one file configures both
    methods and the baseline shares the pipeline's ``refine`` settings, and a ``multimap:`` section
    of :class:`~nr_reloc.multimap.MultiMapConfig` keys (read by :func:`load_multimap_config`).
    """
    from nr_reloc.pipeline import RelocalizerConfig

    if path is None:
        # The CLI sets torch's threads itself (--threads); routing uses that setting.
        return RelocalizerConfig(torch_threads=0), None
    data = _read_yaml(path)
    baseline = data.pop("baseline", None)
    data.pop("multimap", None)
    data.setdefault("torch_threads", 0)  # --threads decides unless the file says otherwise
    return RelocalizerConfig.from_dict(data, str(path)), baseline


def load_multimap_config(path: str | os.PathLike | None, overrides: dict | None = None) -> Any:
    """The MultiMapConfig of the ``multimap:`` section of the relocalizer YAML at ``path`` (defaults
    without a file or a section), with ``overrides`` (command-line values, None entries skipped) on top."""
    from nr_reloc.multimap import MultiMapConfig

    data = dict((_read_yaml(path).get("multimap") or {}) if path is not None else {})
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return MultiMapConfig.from_dict(data, f"{path}: multimap" if path is not None else None)


def add_set_arguments(p: argparse.ArgumentParser, map_id: bool = False) -> None:
    """The options of a command that takes a map set in place of a map (``map_id``: also ``--map-id``)."""
    g = p.add_argument_group("map sets (made by 'nr-reloc mapset')")
    if map_id:
        g.add_argument("--map-id", metavar="ID", help="search only this map of the set (an id the set does not "
                       "hold fails each frame with the reason unknown_map)")
    g.add_argument("--truth-map", metavar="ID",
                   help="the map of the set whose frame the query's ground truth is in (eval: needed with ground truth "
                   "when the set holds several maps; relocalize: errors are given for poses in it only)")
    g.add_argument("--top-k", type=int, metavar="K", help="maps the pipeline may run on per frame (overrides multimap.top_k)")
    g.add_argument("--max-loaded-maps", type=int, metavar="N",
                   help="maps kept loaded at once (overrides multimap.max_loaded_maps)")


def set_only_options(args: argparse.Namespace, names: tuple[str, ...]) -> None:
    """Refuse (UsageError) any of the options ``names`` (dests) given with a single map."""
    given = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n, None) is not None]
    if given:
        raise UsageError(f"{', '.join(given)} only appl{'y' if len(given) > 1 else 'ies'} to a map set; "
                         f"{args.map_dir} is a single map")


def build_set_method(args: argparse.Namespace, device: str):
    """The MultiMapRelocalizer of the set ``args.map_dir`` (``--method`` must be nr), configured from
    ``args.config`` and ``--top-k`` / ``--max-loaded-maps``.

    Raises:
        UsageError: ``--method baseline``.
        MapSetError: the set cannot be read.
    """
    if args.method != "nr":
        raise UsageError(f"--method {args.method} takes a single map; {args.map_dir} is a map set "
                         "(relocalize against one of its maps, or use --method nr)")
    from nr_reloc.multimap import MultiMapRelocalizer

    cfg, _ = load_config(args.config)
    mcfg = load_multimap_config(args.config, {"top_k": args.top_k, "max_loaded_maps": args.max_loaded_maps,
                                              "device": device})
    return MultiMapRelocalizer(args.map_dir, mcfg, cfg)


def truth_map_of(reloc: Any, truth_map: str | None, has_ground_truth: bool) -> str | None:
    """The map of the set ``reloc.map_set`` the ground truth is in: ``truth_map`` (checked), the only
    map of a one-map set, or None where the sequence has no ground truth.

    Raises:
        MapSetError: ``truth_map`` is not a map of the set.
        UsageError: the set holds several maps, the sequence has ground truth, and no ``truth_map``.
    """
    s = reloc.map_set
    if truth_map is not None:
        return s.entry(truth_map).id
    if len(s) == 1:
        return s.ids()[0]
    if has_ground_truth:
        raise UsageError(f"the query has ground truth and the set {s.path} holds {len(s)} maps ({', '.join(s.ids())}): "
                         "name the one the ground truth is in with --truth-map ID")
    return None


def build_method(method: str, map_dir: str | os.PathLike, config_path: str | None, device: str = "cpu"):
    """(relocalizer, scene model) for ``method`` ``"nr"`` (the neural-routing pipeline) or
    ``"baseline"`` (FPFH + RANSAC, refined like the pipeline)."""
    from nr_reloc.mapdir import MapDirectory

    if method not in METHODS:
        raise NrRelocError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    md = MapDirectory(map_dir)
    cfg, baseline_cfg = load_config(config_path)
    if method == "nr":
        from nr_reloc.pipeline import Relocalizer

        reloc = Relocalizer.from_map_dir(md, cfg, device=device)
        scene = getattr(reloc, "scene", None)
        if scene is None:
            from nr_reloc.scene import SceneModel

            scene = SceneModel.load(md)
        return reloc, scene
    from nr_reloc.baseline import BaselineConfig, GlobalRegistrationBaseline
    from nr_reloc.scene import SceneModel

    scene = SceneModel.load(md)
    bcfg = BaselineConfig.from_dict(baseline_cfg, f"{config_path}: baseline")
    reloc = GlobalRegistrationBaseline.from_scene(scene, bcfg, cfg.refine, use_refinement=cfg.use_refinement)
    return reloc, scene


def resolve_device(device: str) -> str:
    if device != "auto":
        return device
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:
        return "cpu"
