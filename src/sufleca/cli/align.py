"""``sufleca align``: align one CAD to one instance of a user's own RGB-D image."""

from __future__ import annotations

import argparse

import numpy as np

from ..config import DEFAULT_VERIFY_TOP
from ..errors import InputError
from ..types import AlignmentResult, ResizeNote
from .options import add_mask_options, add_model_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("align", help="align one CAD to one instance in an RGB-D image",
                       description="Align a CAD mesh to the instance given by a mask. Writes result.json, "
                                   "overlay.png and scene.glb into --out. Exit 0 with a result (any status); "
                                   "exit 2 on invalid input.")
    p.add_argument("--image", required=True, help="RGB image (PNG/JPEG)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--depth", help="depth map: 16-bit PNG (see --depth-scale) or .npy in metres")
    source.add_argument("--depth-model", default=None, metavar="M", help="instead of --depth: estimate metric depth "
                        "from the image with a monocular model (a save_pretrained folder or a hub id; Depth Anything "
                        "V2 metric, ZoeDepth, Depth Pro; extra vit; docs/depth.md)")
    p.add_argument("--depth-scale", type=float, default=None,
                   help="depth units per metre (default: 1000, millimetres, for a PNG; 1, metres, for .npy)")
    add_mask_options(p)
    p.add_argument("--intrinsics", required=True, help="JSON file (fx, fy, cx, cy or K) or 'fx,fy,cx,cy'")
    p.add_argument("--cad", default=None, help="CAD mesh (.obj .ply .off .stl .glb .gltf)")
    p.add_argument("--index", default=None, help="retrieval index: retrieve the CAD when --cad is not given")
    p.add_argument("--category", default=None, help="category gate for retrieval with --index")
    p.add_argument("--head", default="auto", help="retrieval head with --index: auto (whatever the index was "
                   "built with), none, or a head file")
    p.add_argument("--verify-top", type=int, default=DEFAULT_VERIFY_TOP, metavar="K",
                   help=f"with --index: align the K best retrieved CADs and keep the one whose verified fit "
                        f"explains the observation best (default {DEFAULT_VERIFY_TOP}; 1 = the top CAD only)")
    p.add_argument("--up-axis", default="+y", help="the CAD's up axis (default +y)")
    p.add_argument("--cad-scale", type=float, default=1.0,
                   help="multiply the CAD's coordinates by this to get metres (0.001 for a CAD in millimetres)")
    p.add_argument("--no-unit-check", action="store_true",
                   help="accept a masked median depth outside 0.1-20 m and a CAD extent outside 0.01-20 units")
    p.add_argument("--gravity", default=None, metavar="GX,GY,GZ",
                   help="direction of gravity in the camera frame (x right, y down, z forward), e.g. 0,1,0 for a "
                        "level camera: turns on the upright prior of render-and-compare verification and sets the up "
                        "of step 12 (the box set down on the surface under it; else estimated from the depth)")
    add_model_options(p, config_help="YAML/JSON AlignerConfig overrides",
                      pool_cache_help="render pool cache folder (default: user cache)")
    p.add_argument("--out", default="align_out", help="output folder (default align_out)")
    p.set_defaults(func=run)


def load_config_file(path: str | None):
    """An AlignerConfig from a YAML or JSON file of overrides (None -> defaults)."""
    from ..config import AlignerConfig

    if path is None:
        return AlignerConfig()
    from ..io import read_mapping_file

    data = read_mapping_file(path, "config")
    return AlignerConfig.from_dict(data)


def read_inputs(args: argparse.Namespace, depth_model=None):
    """The checked inputs of ``sufleca align``: (image (H,W,3) uint8, depth (H,W) metres, mask (H,W)
    bool, camera); an ``InputError`` in one line for anything wrong (shapes, an empty mask, no depth
    in it, implausible depth units unless ``--no-unit-check``, a bad ``--cad-scale``). With
    ``depth_model`` (``--depth-model``, a ``depth.MonocularDepth``) the depth is its estimate, made
    once the mask and the intrinsics are checked, and the unit check applies to it."""
    from ..io import (
        check_depth_units,
        default_depth_scale,
        parse_intrinsics,
        read_depth,
        read_image,
        read_mask,
    )

    image = read_image(args.image)
    H, W = image.shape[:2]
    if depth_model is None:
        depth = read_depth(args.depth, args.depth_scale)
        if depth.shape != (H, W):
            raise InputError(f"depth: {args.depth} is {depth.shape[1]}x{depth.shape[0]} but the image is {W}x{H}")
    mask = read_mask(args.mask, args.instance)
    if mask.shape != (H, W):
        raise InputError(f"mask: {args.mask} is {mask.shape[1]}x{mask.shape[0]} but the image is {W}x{H}")
    if not mask.any():
        what = f"instance {args.instance}" if args.instance is not None else "nonzero pixel"
        raise InputError(f"mask: {args.mask} has no {what}")
    camera = parse_intrinsics(args.intrinsics, W, H)
    if depth_model is not None:
        depth = depth_model.estimate(image, camera)
    source = args.depth if depth_model is None else f"the estimate of {depth_model.source}"
    if not np.any(depth[mask] > 0):
        raise InputError(f"depth: {source} has no valid pixel inside the mask")
    if not args.no_unit_check and depth_model is None:
        check_depth_units(depth, mask, args.depth, args.depth_scale or default_depth_scale(args.depth))
    elif not args.no_unit_check:
        from ..depth.model import check_estimate_units

        check_estimate_units(depth, mask, depth_model)
    if not (np.isfinite(args.cad_scale) and args.cad_scale > 0):
        raise InputError(f"--cad-scale: must be a positive number, got {args.cad_scale}")
    return image, depth, mask, camera


def align_retrieved_cad(args: argparse.Namespace, aligner, observation, model):
    """``--index``: align the ``--verify-top`` best retrieved CADs, print one line per candidate and
    return (the kept result, its mesh, its mesh path, the ``retrieval`` and ``candidates`` entries
    of ``result.json``)."""
    from ..retrieval.open import open_index
    from ..retrieval.verified import align_retrieved

    index, r_model = open_index(args.index, model, args.head)
    cands, chosen = align_retrieved(aligner, observation, index, featurizer=r_model, k=args.verify_top,
                                    category=args.category, up_axis=args.up_axis, cad_scale=args.cad_scale,
                                    unit_check=not args.no_unit_check)
    pick = cands[chosen if chosen is not None else 0]
    extra = {"retrieval": [{"cad_id": c.hit.cad_id, "mesh_path": c.hit.mesh_path, "score": float(c.hit.score)}
                           for c in cands],
             "candidates": [c.to_dict() for c in cands]}
    for c in cands:
        print(f"candidate {c.hit.rank} {c.hit.cad_id}: retrieval {c.hit.score:.3f}, {c.result.status}, "
              f"verification {'n/a' if c.score is None else f'{c.score:.3f}'}" + ("  <- chosen" if c.chosen else ""))
    return pick.result, pick.mesh, pick.hit.mesh_path, extra


def run(args: argparse.Namespace) -> int:
    from ..io import check_writable_dir
    from ..models.registry import resolve_device
    from ..outputs import prepare_out_dir, write_alignment_outputs
    from ..pool import default_cache_dir
    from ..render.mesh import check_cad_units, load_mesh

    out = prepare_out_dir(args.out)
    pool_cache = check_writable_dir(args.pool_cache if args.pool_cache is not None else default_cache_dir(),
                                    "--pool-cache")
    resolve_device(args.device)
    depth_model = open_depth_model(args)
    image, depth, mask, camera = read_inputs(args, depth_model)
    config = load_config_file(args.config)
    up_cam = None if args.gravity is None else -parse_vector(args.gravity, "--gravity")

    from ..models.registry import load_featurizer
    from ..pipeline import Aligner
    from ..types import Observation

    model = load_featurizer(args.model, device=args.device)
    aligner = Aligner(config, model=model, pool_cache=pool_cache)
    observation = Observation(image, depth, mask, camera, up_cam=up_cam)
    payload_extra: dict = {}
    if args.cad is None:
        if args.index is None:
            raise InputError("--cad: give a CAD mesh, or --index to retrieve one")
        result, mesh, cad_path, payload_extra = align_retrieved_cad(args, aligner, observation, model)
    else:
        cad_path = args.cad
        mesh = load_mesh(cad_path, up_axis=args.up_axis)
        if args.cad_scale != 1.0:
            mesh = mesh.scaled(args.cad_scale)
        if not args.no_unit_check:
            check_cad_units(mesh, str(cad_path))
        result = aligner.align(observation, mesh)
    payload = result.to_dict()
    payload.update({"cad": str(cad_path), "cad_scale": args.cad_scale, "image": str(args.image),
                    "depth_input": depth_input(args, depth_model)})
    payload.update(payload_extra)
    resized = result.resized
    if resized is not None:  # the pictures at the resolution it was aligned at (a full-size overlay costs gigabytes)
        from ..geometry.resize import resize_frame

        small = resize_frame(image, depth, [], camera=camera, width=resized.to[0], height=resized.to[1])
        image, camera = small.image, small.camera
    written = write_alignment_outputs(out, image, camera, results=[result], meshes=[mesh], labels=[mesh.name],
                                      payload=payload)
    if resized is not None:
        print(resize_note(resized))
    print(summary_line(result))
    if result.ok:
        T = result.T_cam_from_cad
        print("t (m)", np.round(T.t, 4).tolist(), " s", np.round(T.s, 4).tolist())
    elif result.message:
        print(f"  {result.message}")
    note = "" if any(p.name == "scene.glb" for p in written) else " (no scene.glb: nothing to show)"
    print("wrote " + ", ".join(str(p) for p in written) + note)
    return 0


def open_depth_model(args: argparse.Namespace):
    """``--depth-model``: the checked ``depth.MonocularDepth`` (its weights load on first use), or
    None with ``--depth``."""
    if args.depth_model is None:
        return None
    if args.depth_scale is not None:
        raise InputError("--depth-scale: only with --depth (a depth model gives metres)")
    from ..depth import MonocularDepth

    return MonocularDepth(args.depth_model, device=args.device, what="--depth-model")


def depth_input(args: argparse.Namespace, depth_model) -> dict:
    """result.json's ``depth_input``: the depth file and its scale, or the depth model (its weights
    hash, backend, range, assumed camera) and what its estimate said."""
    if depth_model is None:
        from ..io import default_depth_scale

        return {"kind": "file", "path": str(args.depth),
                "depth_scale": args.depth_scale or default_depth_scale(args.depth)}
    note = depth_model.last_note
    return {**depth_model.to_dict(), "estimate": None if note is None else note.to_dict()}


def parse_vector(text: str, flag: str) -> np.ndarray:
    """'x,y,z' -> a non-zero (3,) float vector, or InputError naming ``flag``."""
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise InputError(f"{flag}: expected three numbers 'x,y,z', got {text!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise InputError(f"{flag}: expected a non-zero vector 'x,y,z', got {text!r}")
    return v


def resize_note(resized: ResizeNote) -> str:
    """The note line for a frame aligned at a reduced resolution (``AlignmentResult.resized``)."""
    (w, h), (w2, h2) = resized.size, resized.to
    return f"note: {w}x{h} frame processed at {w2}x{h2} (max_pixels {resized.max_pixels})"


def summary_line(result: AlignmentResult) -> str:
    """The one-line summary ``sufleca align`` prints for a result."""
    t = result.timings_ms.get("total", 0.0)
    fit = "n/a" if result.fit_score is None or not np.isfinite(result.fit_score) else f"{result.fit_score:.2f}"
    line = (f"status {result.status}  view {result.view}  correspondences {result.n_correspondences}  "
            f"inliers {result.n_inliers}  fit {fit}  {t:.0f} ms")
    unc = result.uncertainty
    if unc is not None:
        line += (f"  std rot {np.max(unc.rotation_deg):.1f} deg, t {np.max(unc.translation_cm):.1f} cm, "
                 f"s {np.max(unc.scale_pct):.1f} %")
    from ..verification import RenderOutcome  # only render-and-compare gives a verdict

    ver = result.verification
    if result.ok and result.confident is False and isinstance(ver, RenderOutcome):
        line += (f"  NOT CONFIDENT (the render explains {100 * ver.score.depth_agreement:.0f}% of the observed "
                 f"depth, {100 * ver.score.free_space:.0f}% of it lies in free space)")
    return line
