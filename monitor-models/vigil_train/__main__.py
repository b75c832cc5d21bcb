"""`python -m vigil_train probe|safe --log LOG... --layer L --out DIR`: train a head from vigil logs.

`python -m vigil_train card DIR` writes DIR/MODEL_CARD.md from the files in DIR;
`python -m vigil_train curve DIR SCALE=POINT_DIR...` gathers the metrics of heads trained at
several simulator noise levels into DIR/noise_curve.json (scripts/noise_curve.sh);
`python -m vigil_train half DIR --log LOG...` stores each head's wide input projection in
float16 and records how far its outputs moved on the logs' features.

Exit codes: 0 done, 2 the logs or options cannot give a model (the message says what is
missing), 1 anything unexpected.
"""

import argparse
import json
import sys

from vigil_tools.dataset import DatasetError

from . import TrainError, card, half, probe, safe


def _tokens(text):
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not START:END") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= START < END")
    return (a, b)


def _ints(text):
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of sizes") from None


def _data_args(p, writes):
    """The options every head shares: where the features come from and where the model goes."""
    p.add_argument("--log", action="append", required=True, help="a log file, rotated set or directory (repeatable)")
    p.add_argument("--layer", type=int, required=True, help="hidden layer to read (hidden_pooled/<layer>)")
    p.add_argument("--out", required=True, help=f"model directory: {writes} are written there")
    p.add_argument("--tokens", type=_tokens, help="token range START:END to pool over (default: the logged range)")
    p.add_argument("--source", default="base", help="the VLA source the features come from")


def _point(text):
    scale, sep, d = text.partition("=")
    try:
        value = float(scale)
    except ValueError:
        value = None
    if not sep or value is None or not d:
        raise argparse.ArgumentTypeError(f"{text!r} is not SCALE=DIR")
    return (value, d)


def parser():
    p = argparse.ArgumentParser(prog="vigil_train", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    pr = sub.add_parser("probe", help="the hidden-state 3D target probe (PCA + MLP), docs/MONITORS.md §1")
    _data_args(pr, "probe.onnx and probe.json")
    pr.add_argument("--components", type=int, default=64, help="PCA components")
    pr.add_argument("--hidden", type=_ints, default=(256, 256), help="MLP hidden sizes, comma-separated")
    pr.add_argument("--holdout", type=float, default=0.2, help="share of episodes held out for the metrics")
    pr.add_argument("--seed", type=int, default=0, help="seed of the exported probe's split and fit")
    pr.add_argument("--seeds", type=_ints, default=(), help="more seeds to repeat the split and fit with, for the metrics' spread (comma-separated)")
    pr.add_argument("--max-iter", type=int, default=200, help="MLP training epochs at most")
    pr.add_argument("--no-baseline", action="store_true", help="skip the ridge linear probe")
    sf = sub.add_parser("safe", help="a SAFE failure-score head (MLP or LSTM), with SAFE's seen/unseen protocol, docs/MONITORS.md §3")
    _data_args(sf, "safe_<head>.onnx and safe_<head>.json")
    sf.add_argument("--head", choices=sorted(safe.HEADS), default="mlp", help="mlp: per-step p summed over the episode; lstm: streaming over the episode")
    sf.add_argument("--hidden", type=int, default=256, help="hidden size (MLP layers, LSTM state)")
    sf.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    sf.add_argument("--batch", type=int, default=16, help="LSTM: episodes per update (the MLP updates per episode)")
    sf.add_argument("--epochs", type=int, default=10, help="passes over the training episodes")
    sf.add_argument("--seeds", type=_ints, default=(0, 1, 2), help="seeds of the protocol's task splits, comma-separated")
    sf.add_argument("--seed", type=int, default=0, help="seed of the exported head's fit")
    sf.add_argument("--components", type=int, default=0, help="whitened PCA components before the MLP (0: standardised features, as SAFE)")
    cd = sub.add_parser("card", help="write DIR/MODEL_CARD.md from DIR's manifests, attention.toml and recipe.json")
    cd.add_argument("dir", help="a model directory")
    cv = sub.add_parser("curve", help="gather heads trained at several noise scales into DIR/noise_curve.json")
    cv.add_argument("dir", help="the model directory the curve belongs to")
    cv.add_argument("points", nargs="+", type=_point, help="SCALE=DIR: a noise scale and the directory of the heads trained at it")
    cv.add_argument("--command", dest="command_line", required=True, help="what made the points (written to the curve)")
    cv.add_argument("--data", required=True, help="the data command of a point, S standing for the scale")
    hf = sub.add_parser("half", help="store each head's wide input projection in float16 (half the bytes a step reads), checked against the float32 graph on logged features")
    hf.add_argument("dir", help="a model directory (its manifests and ONNX files are rewritten)")
    hf.add_argument("--log", nargs="+", required=True, help="vigil logs (files or directories) with the heads' layers' pooled features, for the check")
    hf.add_argument("--min-rows", type=int, default=half.MIN_ROWS, help="convert a MatMul's constant operand when it has at least this many rows")
    hf.add_argument("--episodes", type=int, default=50, help="episodes of the logs to check on")
    hf.add_argument(
        "--lstm",
        action="store_true",
        help="also write out a large streaming LSTM's step (W and R of at least 256 × --min-rows values) with its products in float16; off by default: no gain measured in the 50 Hz openvla system",
    )
    return p


def main(argv=None):
    args = parser().parse_args(argv)
    if args.command == "card":
        try:
            print(json.dumps({"card": str(card.write(args.dir))}))
        except (OSError, KeyError, ValueError) as e:
            print(f"vigil_train: error: {args.dir}: cannot write a card: {e!r}", file=sys.stderr)
            return 2
        return 0
    if args.command == "curve":
        try:
            print(json.dumps({"curve": str(card.curve(args.dir, args.command_line, args.data, args.points))}))
        except (OSError, KeyError, ValueError) as e:
            print(f"vigil_train: error: cannot gather the curve: {e!r}", file=sys.stderr)
            return 2
        return 0
    if args.command == "half":
        try:
            print(json.dumps({"half": half.convert(args.dir, args.log, args.min_rows, args.episodes, args.lstm)}))
        except (TrainError, DatasetError, OSError, KeyError, ValueError) as e:
            print(f"vigil_train: error: {args.dir}: {e}", file=sys.stderr)
            return 2
        return 0
    try:
        if args.command == "probe":
            m = probe.train(
                args.log, args.layer, args.out, args.tokens, args.source, args.components, args.hidden,
                args.holdout, args.seed, args.max_iter, not args.no_baseline, args.seeds,
            )
        else:
            options = dict(hidden=args.hidden, epochs=args.epochs, components=args.components, lr=args.lr)
            if args.head == "lstm":
                options["batch_size"] = args.batch
            m = safe.train(args.log, args.layer, args.out, args.tokens, args.source, args.head, args.seeds, args.seed, **options)
    except (TrainError, DatasetError, FileNotFoundError) as e:
        print(f"vigil_train: error: {e}", file=sys.stderr)
        return 2
    metrics = m["metrics"].get("summary", m["metrics"])
    print(json.dumps({"model": m["kind"], "out": args.out, "metrics": metrics}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
