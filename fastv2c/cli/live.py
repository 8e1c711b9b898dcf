"""``fastv2c live CHECKPOINT --source realsense|bag:FILE|pngs:DIR|synthetic``: the pipeline on a depth stream.

Shows the depth image with the skeleton, frames/s and per-stage latency in a window (``--window``),
writes the same view to a video (``--record out.mp4``) and the joints with timestamps and status
to ``--out joints.jsonl``; any of them works on a headless machine. Ctrl-C (or Esc/q in the window)
ends it with its files complete, and prints the per-stage latency.
"""

from __future__ import annotations

import argparse
import json
import sys

from fastv2c.cli.progress import add_progress_flag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None,
                        help="trained model (default: the pretrained pair shipped in the package, checked by sha256)")
    parser.add_argument("--source", default="synthetic",
                        help="realsense[:SERIAL], bag:FILE (a RealSense recording), pngs:DIR (16-bit PNGs + "
                             "intrinsics.json) or synthetic (default)")
    parser.add_argument("--out", default=None, metavar="JSONL", help="write one JSON line per frame here (default: not written)")
    parser.add_argument("--record", default=None, metavar="VIDEO", help="write the view to this .mp4/.avi (default: not written)")
    parser.add_argument("--window", action="store_true", help="show the view in a window (needs a display)")
    parser.add_argument("--hand", choices=("right", "left", "auto"), default="right",
                        help="the hand in view (the model knows right hands: left is mirrored; auto tries both)")
    parser.add_argument("--no-smooth", action="store_true", help="turn the One Euro filter off")
    parser.add_argument("--no-forearm-cut", action="store_true",
                        help="keep the forearm (by default it is cut at the previous frame's wrist while tracking)")
    parser.add_argument("--min-cutoff", type=float, default=1.0, help="One Euro cut-off at rest, Hz (default 1)")
    parser.add_argument("--beta", type=float, default=0.02, help="One Euro speed coefficient (default 0.02)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--network", choices=("auto", "torch", "onnxruntime", "openvino", "onnxruntime-sparse",
                                              "openvino-sparse", "openvino-sparse-int8"), default="auto",
                        help="the CPU's network engine (default auto: the fastest installed; CUDA runs torch)")
    parser.add_argument("--frames", type=int, default=None,
                        help="stop after this many frames (default: at the end of the stream, or Ctrl-C)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of pngs/synthetic timestamps and of --record")
    add_progress_flag(parser)


def run(args) -> int:
    from fastv2c.live.loop import LivePipeline, run_live
    from fastv2c.live.source_spec import open_source

    from fastv2c.files import check_file_target

    for written in (args.out, args.record):  # before the camera and the model start
        if written is not None:
            check_file_target(written)
    checkpoint, localizer = args.checkpoint, "auto"
    if checkpoint is None:
        from fastv2c.nn.weights import shipped_weights
        checkpoint, localizer = shipped_weights()
    pipeline = LivePipeline.from_checkpoint(checkpoint, localizer=localizer, device=args.device, hand=args.hand,
                                            smooth=not args.no_smooth, min_cutoff=args.min_cutoff, beta=args.beta,
                                            cut_forearm=not args.no_forearm_cut, network=args.network)
    view = None
    if args.window or args.record:
        from fastv2c.datasets import dataset_of
        from fastv2c.live.view import LiveView
        try:
            view = LiveView(window=args.window, record=args.record, fps=args.fps,
                            edges=dataset_of(pipeline.config).edges)
        except ImportError as exc:  # OpenCV missing: say which flags need it and what works without
            raise ImportError(f"--window and --record: {exc}; --out joints.jsonl works without it") from None
    kwargs = {"fps": args.fps} if args.source.startswith(("pngs:", "synthetic")) else {}
    source = open_source(args.source, **kwargs)  # last: the window (or its refusal) comes before the camera
    print(f"fastv2c live: {source.describe()}; model {checkpoint}; hand {args.hand}; device {args.device}",
          file=sys.stderr)
    summary = run_live(source, pipeline, out_jsonl=args.out, view=view, max_frames=args.frames)
    print(f"fastv2c live: {summary['frames']} frames at {summary['frames_per_s']:.1f} frames/s; network "
          f"{summary.get('engine')} ({summary.get('precision')})", file=sys.stderr)
    print(json.dumps(summary))
    return 130 if summary["ended"] == "interrupted" else 0
