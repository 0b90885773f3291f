"""The `puppeteer3d` command: serve the API (+ workers), run one worker, or rig/animate/inspect/convert in-process."""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
WORKER_SHUTDOWN_S = 20.0
WORKER_RESTART_S = 5.0


def _serve(args) -> int:
    import uvicorn

    from api.app import create_app
    from api.process_groups import stop_groups
    from services.pipeline.backend import open_backend
    from services.settings import Settings
    from workers.sweeper import run_forever

    settings = Settings()
    backend = open_backend(settings)
    if backend.store.has_api_keys():
        print("API keys are configured: every request needs 'Authorization: Bearer <key>'.", flush=True)
    else:
        print("No API keys configured: every request is accepted as the single local tenant "
              "(create one with `puppeteer3d keys create TENANT`).", flush=True)
    print(f"job store: {settings.effective_database_url.split('@')[-1]}; blobs: "
          f"{settings.s3_endpoint_url or settings.blob_dir}; broker: {'redis' if settings.redis_url else settings.broker_dir}",
          flush=True)
    workers: list[subprocess.Popen] = []
    stop, restarting = threading.Event(), threading.Lock()
    if not args.no_workers:
        from services.pipeline.flow import QUEUES, WEBHOOK_QUEUE

        env = {**os.environ, "PUPPETEER3D_DATA_DIR": str(settings.data_dir)}
        commands = [["--queue", q] for q in QUEUES]
        # webhook deliveries wait on the network: threads, no prefork children
        commands.append(["--queue", WEBHOOK_QUEUE, "--pool", "threads", "--concurrency", "4"])

        def start(extra):  # each worker leads its own process group, so stopping it also stops its pool children
            return subprocess.Popen([sys.executable, "-m", "api.cli", "worker", *extra], cwd=REPO, env=env,
                                    start_new_session=True, preexec_fn=_die_with_parent)

        workers.extend(start(extra) for extra in commands)
        threading.Thread(target=_supervise, args=(workers, commands, start, stop, restarting),
                         daemon=True).start()
    from workers.tasks import enqueue

    threading.Thread(target=run_forever, args=(backend, enqueue, stop), daemon=True).start()
    # uvicorn re-raises SIGTERM/SIGINT after its graceful shutdown; with a Python handler installed that becomes
    # SystemExit here, so the finally below still stops the workers
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        if args.api_processes > 1:
            # each process builds its own app and stores from the environment (create_app's defaults); the rate
            # limit is shared through Redis when REDIS_URL is set, else it applies per process
            uvicorn.run("api.app:create_app", factory=True, workers=args.api_processes, host=args.host,
                        port=args.port, log_level="warning")
        else:
            uvicorn.run(create_app(settings, backend=backend), host=args.host, port=args.port, log_level="warning")
    finally:
        stop.set()
        with restarting:  # no worker is being replaced while they are stopped
            stop_groups(workers, grace_s=WORKER_SHUTDOWN_S)
    return 0


def _supervise(workers: list, commands: list, start, stop: threading.Event, restarting: threading.Lock,
               poll_s: float = 1.0) -> None:
    """Restart any worker of ``serve`` that exits while the server runs (a crash, the OOM killer), at most once
    per WORKER_RESTART_S each: its queue would otherwise wait forever. The jobs it held are redelivered (acks
    late) or resumed by the sweeper."""
    last = [0.0] * len(workers)
    while not stop.wait(poll_s):
        with restarting:
            for i, p in enumerate(workers):
                if p.poll() is not None and not stop.is_set() and time.monotonic() - last[i] >= WORKER_RESTART_S:
                    print(f"worker {' '.join(commands[i])} exited with {p.returncode}; restarting it", flush=True)
                    last[i] = time.monotonic()
                    workers[i] = start(commands[i])


def _die_with_parent() -> None:
    """In a worker child before exec: the kernel sends it SIGTERM if `serve` dies, even by SIGKILL (Linux)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _worker(args) -> int:
    from workers.tasks import app

    argv = ["worker", "-Q", args.queue, "-n", f"{args.queue}@%h", "-c", str(args.concurrency), "-O", "fair",
            "--loglevel", args.loglevel, "--pool", args.pool]
    app.worker_main(argv)
    return 0


def _sweeper(args) -> int:
    from services.pipeline.backend import open_backend
    from services.settings import Settings
    from workers.sweeper import run_forever
    from workers.tasks import enqueue

    run_forever(open_backend(Settings()), enqueue, threading.Event())
    return 0


def _rig(args) -> int:
    from services.assets.glb_writer import write_glb
    from services.assets.mesh_io import load_mesh
    from services.pipeline.methods import glb_extras
    from services.pipeline.rigging import rig_mesh

    mesh = load_mesh(args.mesh)
    rig, chosen = rig_mesh(mesh, args.skeleton, args.skin, max_joints=args.max_joints,
                           decoding=args.skeleton_decoding)
    write_glb(mesh, rig, args.output, influences=args.influences,
              extras=glb_extras({kind: c.as_dict() for kind, c in chosen.items()}))
    made_by = ", ".join(f"{kind} {c.method}" + (f" ({c.checkpoint_name})" if c.checkpoint else "")
                        for kind, c in chosen.items())
    print(f"{args.output}: {len(mesh.vertices)} vertices, {rig.num_joints} joints; {made_by}")
    return 0


def _animate(args) -> int:
    from services.animation.api import animate
    from services.assets.glb_writer import write_glb
    from services.assets.gltf_reader import read_skinned

    asset = read_skinned(args.rigged)
    from tqdm import tqdm

    with tqdm(total=100, unit="%", desc="animate") as bar:
        def progress(p):
            bar.update(max(0, int(p) - bar.n))

        depth = None
        if args.depth_model:
            from services.animation.depth import DepthModel, DepthModelConfig

            depth = DepthModel(args.depth_model, DepthModelConfig(output=args.depth_output))
        motion, report, preview = animate(asset.mesh, asset.rig, args.video, camera=args.camera, fps=args.fps,
                                          max_seconds=args.max_seconds, progress=progress, depth=depth)
    write_glb(asset.mesh, asset.rig, args.output, motion=motion, extras=asset.extras)
    out = Path(args.output)
    out.with_suffix(".preview.mp4").write_bytes(preview)
    out.with_suffix(".report.json").write_text(json.dumps(report, indent=2))
    print(f"{out}: {motion.num_frames} frames at {motion.fps:g} fps; preview {out.with_suffix('.preview.mp4')}")
    return 0


def _inspect(args) -> int:
    from services.assets.inspect import inspect_file

    report = inspect_file(args.file)
    print(json.dumps(report, indent=2, default=str))
    return 1 if report.get("problems") and args.strict else 0


def _convert(args) -> int:
    from services.assets.convert import convert

    convert(args.input, args.output, rig_txt=args.rig)
    print(args.output)
    return 0


def _keys(args) -> int:
    from services.pipeline.backend import open_backend
    from services.settings import Settings

    store = open_backend(Settings()).store
    store.ensure_tenant(args.tenant)
    print(store.create_api_key(args.tenant).secret)
    return 0


def _data_build(args) -> int:
    from services.data.build import build_dataset

    sources = args.sources or [str(REPO.parent / "shared" / "data" / "rigged")]
    manifest = build_dataset(args.out, sources, args.procedural, seed=args.seed, workers=args.workers)
    print(json.dumps({k: v for k, v in manifest.items() if not isinstance(v, (list, dict))}, indent=2))
    return 0


def _eval_animation(argv: list[str]) -> int:
    """`eval animation --data DIR --json OUT`: render each animated skinned GLB's first clip, recover it from the
    video, and score joint error, silhouette IoU, jitter and time (services.animation.protocol)."""
    from services.animation.protocol import evaluate_folder

    p = argparse.ArgumentParser(prog="puppeteer3d eval animation", description=_eval_animation.__doc__)
    p.add_argument("--data", required=True, help="folder searched recursively for animated skinned .glb files")
    p.add_argument("--json", help="write {summary, assets} here")
    p.add_argument("--background", default="white", choices=["white", "noise"])
    p.add_argument("--seconds", type=float, default=5.0)
    args = p.parse_args(argv)
    result = evaluate_folder(args.data, background=args.background, seconds=args.seconds,
                             on_asset=lambda r: print(json.dumps({k: v for k, v in r.items()
                                                                  if not isinstance(v, (list, dict))}), flush=True))
    print(json.dumps(result["summary"], indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=str))
    return 0


def _demo(args) -> int:
    from api.demo import run_demo

    return run_demo(Path(args.out))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="puppeteer3d", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("serve", help="run the API and one worker per queue")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--no-workers", action="store_true")
    s.add_argument("--api-processes", type=int, default=int(os.environ.get("P3D_API_PROCESSES", 1)),
                   help="HTTP server processes (default $P3D_API_PROCESSES or 1); more use more cores")
    s.set_defaults(fn=_serve)
    s = sub.add_parser("worker", help="run one Celery worker")
    s.add_argument("--queue", required=True, choices=["skeleton", "skin", "animate", "webhooks"])
    s.add_argument("--concurrency", type=int, default=1)
    s.add_argument("--pool", default="prefork", choices=["prefork", "solo", "threads"])
    s.add_argument("--loglevel", default="WARNING")
    s.set_defaults(fn=_worker)
    from api.submit import add_parser as _add_submit

    _add_submit(sub)
    s = sub.add_parser("sweeper", help="re-enqueue jobs whose messages vanished and delete expired jobs")
    s.set_defaults(fn=_sweeper)
    s = sub.add_parser("rig", help="rig a mesh in-process (no server)")
    s.add_argument("mesh")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--skeleton", default="auto", choices=["auto", "model", "geometric", "official"])
    s.add_argument("--skin", default="auto", choices=["auto", "model", "geometric", "official"])
    s.add_argument("--skeleton-decoding", default="constrained", choices=["constrained", "exact"],
                   help="with --skeleton official: constrained (grammar mask, deterministic root) or exact (official)")
    s.add_argument("--max-joints", type=int, default=64)
    s.add_argument("--influences", type=int, default=4, choices=[4, 8])
    s.set_defaults(fn=_rig)
    s = sub.add_parser("animate", help="animate a rigged GLB from a video in-process")
    s.add_argument("rigged")
    s.add_argument("video")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--camera", default="auto")
    s.add_argument("--fps", type=float, default=10)
    s.add_argument("--max-seconds", type=float, default=5)
    s.add_argument("--depth-model", help="a monocular depth model as ONNX (e.g. Depth Anything): adds a depth term")
    s.add_argument("--depth-output", default="disparity", choices=["disparity", "depth"],
                   help="what the depth model returns (default disparity: larger is nearer)")
    s.set_defaults(fn=_animate)
    s = sub.add_parser("inspect", help="print a mesh/rig file's contents and problems")
    s.add_argument("file")
    s.add_argument("--strict", action="store_true", help="exit 1 when problems are found")
    s.set_defaults(fn=_inspect)
    s = sub.add_parser("convert", help="convert, e.g. OBJ + RigNet txt -> rigged GLB")
    s.add_argument("input")
    s.add_argument("output")
    s.add_argument("--rig", help="RigNet rig.txt for an OBJ input")
    s.set_defaults(fn=_convert)
    s = sub.add_parser("keys", help="API keys")
    ks = s.add_subparsers(dest="keys_command", required=True)
    k = ks.add_parser("create", help="create a key for TENANT and print it once")
    k.add_argument("tenant")
    k.set_defaults(fn=_keys)
    s = sub.add_parser("data", help="training data")
    ds = s.add_subparsers(dest="data_command", required=True)
    d = ds.add_parser("build", help="build training/validation shards from rigged assets + procedural creatures")
    d.add_argument("--out", required=True)
    d.add_argument("--sources", nargs="*", help="folders or files of rigged assets (default ../shared/data/rigged)")
    d.add_argument("--procedural", type=int, default=2000, help="number of procedural creatures")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--workers", type=int, default=2)
    d.set_defaults(fn=_data_build)
    # `eval` has its own parser (services.eval.evaluate.main); main() hands it the rest of the command line.
    sub.add_parser("eval", help="score skeletons or skin weights with the paper's protocol (see `eval -h`)")
    # `train` has its own parser (services.skeleton.train.main), like `eval`.
    sub.add_parser("train", help="train a network: `train skeleton|skin --data SHARDS --out models/...` (see `train skeleton|skin -h`)")
    s = sub.add_parser("demo", help="start the service, rig the bundled example through it, print the outputs")
    s.add_argument("--out", default="out/demo")
    s.set_defaults(fn=_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:2] == ["eval", "animation"]:
        return _eval_animation(argv[2:])
    if argv[:1] == ["eval"]:
        from services.eval.evaluate import main as eval_main

        return eval_main(argv[1:])
    if argv[:2] == ["train", "skin"]:
        from services.skinning.train import main as train_skin_main

        return train_skin_main(argv[2:])
    if argv[:1] == ["train"]:
        from services.skeleton.train import main as train_main

        return train_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        code = getattr(exc, "code", None)
        if code is None or not isinstance(exc, ValueError):
            raise
        print(f"error [{code}]: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
