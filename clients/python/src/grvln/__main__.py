r"""``python -m grvln``: replay and score an R2R episode set against a server.

python -m grvln replay --server HOST:PORT --episodes FILE --connectivity DIR \\
        [--features TSV | --by-reference] [--limit N] [--concurrency N] [--out FILE] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from typing import Optional

from . import __version__, aio
from .errors import NavigatorError
from .r2r.episodes import check_paths, load_r2r, scans_of
from .r2r.features import FeatureTsv
from .r2r.graph import Connectivity
from .replay import replay, write_submission


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m grvln", description="GRVLN-BERT navigation service client")
    p.add_argument("--version", action="version", version=f"grvln {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("replay", help="replay an R2R episode set against a server and score it")
    r.add_argument(
        "--server", default=os.environ.get("VLN_SERVER", "127.0.0.1:50051"), help="HOST:PORT or https://HOST:PORT"
    )
    r.add_argument("--episodes", required=True, help="R2R episode file (.json or .json.gz)")
    r.add_argument("--connectivity", required=True, help="folder of <scan>_connectivity.json[.gz] graphs")
    form = r.add_mutually_exclusive_group(required=True)
    form.add_argument("--features", help="standard feature TSV (scanId, viewpointId, image_w, image_h, vfov, features)")
    form.add_argument(
        "--by-reference", action="store_true", help="send each viewpoint instead of its features (server --features)"
    )
    r.add_argument("--limit", type=int, help="only the first N episodes")
    r.add_argument("--concurrency", type=int, default=8, help="episodes in flight (default 8)")
    r.add_argument("--max-steps", type=int, default=15, help="most steps per episode (default 15)")
    r.add_argument("--out", help="write the trajectories here (R2R submission JSON; .gz compresses)")
    r.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    r.add_argument("--retries", type=int, default=8, help="retries of a call that could not reach the server")
    r.add_argument("--timeout", type=float, default=30.0, help="deadline of each call, seconds")
    r.add_argument("--tls-ca", default=os.environ.get("VLN_TLS_CA"), help="CA certificate (PEM) of the server's")
    r.add_argument("--tls-cert", default=os.environ.get("VLN_CLIENT_TLS_CERT"), help="client certificate (mutual TLS)")
    r.add_argument("--tls-key", default=os.environ.get("VLN_CLIENT_TLS_KEY"), help="client key (mutual TLS)")
    r.add_argument("--api-key", default=os.environ.get("VLN_API_KEY"), help="API key (or VLN_API_KEY)")
    return p


async def _replay(args: argparse.Namespace) -> int:
    episodes = load_r2r(args.episodes)
    # Only the graphs of the scans the episodes walk in, then the episodes checked against them.
    connectivity = Connectivity.load_dir(args.connectivity, scans_of(episodes))
    check_paths(episodes, connectivity, args.episodes)
    if args.limit is not None:
        episodes = episodes[: args.limit]
    features: Optional[FeatureTsv] = None
    if args.features:
        features = FeatureTsv(args.features, scans=scans_of(episodes))
    async with aio.Navigator(
        args.server,
        tls_ca=args.tls_ca,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        api_key=args.api_key,
        retries=args.retries,
        timeout=args.timeout,
    ) as nav:
        info = await nav.model_info()
        if features is not None and features.dim is not None and features.dim != info.feature_size:
            print(
                f"--features: the server's model reads {info.feature_size} floats per view but {args.features} "
                f"has {features.dim}",
                file=sys.stderr,
            )
            return 2
        if args.by_reference and not info.serves_viewpoint_features:
            print(
                "--by-reference: the server has no feature store (start it with --features); "
                "pass --features TSV to send the features",
                file=sys.stderr,
            )
            return 2
        if not info.trained:
            print(f"warning: the server's model {info.name} is UNTRAINED; expect random behaviour", file=sys.stderr)
        outcome = await replay(
            nav, connectivity, episodes, features=features, concurrency=args.concurrency, max_steps=args.max_steps
        )
    if outcome.retries:
        print(
            f"note: {outcome.retries} calls were retried (the server was unreachable); every step was taken once",
            file=sys.stderr,
        )
    if args.out:
        write_submission(args.out, outcome.entries)
    if args.json:
        print(json.dumps(outcome.as_json()))
    else:
        s, lat = outcome.summary, outcome.latency_ms()
        print(
            f"episodes  {s.episodes}  ({args.episodes})\nTL        {s.tl:.2f} m\nNE        {s.ne:.2f} m\n"
            f"OSR       {s.osr:.4f}\nSR        {s.sr:.4f}\nSPL       {s.spl:.4f}\nnDTW      {s.ndtw:.4f}\n"
            f"SDTW      {s.sdtw:.4f}\nsteps     {outcome.steps} in {outcome.seconds:.2f} s\n"
            f"step latency p50 {lat['p50']:.3f} ms  p90 {lat['p90']:.3f} ms  p99 {lat['p99']:.3f} ms"
        )
        if args.out:
            print(f"trajectories written to {args.out}")
    return 0


def main(argv: Optional[list[str]] = None) -> int:
    """Runs the command line; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        return asyncio.run(_replay(args))
    except NavigatorError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
