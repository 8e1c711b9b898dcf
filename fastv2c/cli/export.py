"""``fastv2c export MODEL OUT.onnx``: the command line of :func:`fastv2c.runtime.export.export_onnx`."""

from __future__ import annotations

from fastv2c.runtime.export import INPUT_NAME, MIN_OPSET, OUTPUT_NAME, export_onnx


def add_arguments(parser) -> None:
    parser.add_argument("checkpoint", help="trained checkpoint (.pt or .safetensors)")
    parser.add_argument("output", help="ONNX file to write, e.g. model.onnx")
    parser.add_argument("--opset", type=int, default=MIN_OPSET, help=f"ONNX opset (>= {MIN_OPSET})")
    parser.add_argument("--no-verify", action="store_true", help="skip the onnxruntime vs torch check")


def run(args) -> int:
    from fastv2c.nn.weights import load_model

    model, config = load_model(args.checkpoint, device="cpu")
    path = export_onnx(model, args.output, opset=args.opset, config=config, verify=not args.no_verify)
    g = model.grid
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB): input {INPUT_NAME} (N, 1, {g}, {g}, {g}) float32, "
          f"output {OUTPUT_NAME} (N, {model.joints}, 3) normalised (map to mm with fastv2c.voxel.reference.target_to_joints)"
          + ("" if args.no_verify else "; onnxruntime agrees with torch"))
    return 0
