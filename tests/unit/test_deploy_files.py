"""No Docker engine runs here, so the compose file and Dockerfiles are checked statically: every image builds from
a Dockerfile in docker/, every COPY source exists, and every entrypoint is a command our CLI accepts."""
import re
import shlex
from pathlib import Path

import yaml

from api.cli import build_parser

REPO = Path(__file__).resolve().parents[2]


def compose():
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def instructions(dockerfile: Path):
    text = re.sub(r"\\\n", " ", dockerfile.read_text())
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            yield op.upper(), rest.strip()


def test_compose_wires_every_service_with_health_checks():
    services = compose()["services"]
    assert {"redis", "postgres", "minio", "api", "worker-skeleton", "worker-skin", "worker-animate"} <= set(services)
    for name in ("redis", "postgres", "minio"):
        assert "healthcheck" in services[name]
    for name in ("api", "worker-skeleton", "worker-skin", "worker-animate"):
        svc = services[name]
        env = svc["environment"]
        assert env["REDIS_URL"].startswith("redis://redis:") and "@postgres:" in env["DATABASE_URL"]
        assert env["S3_ENDPOINT_URL"] == "http://minio:9000"
        assert all(c["condition"] == "service_healthy" for c in svc["depends_on"].values())
        assert svc["restart"] == "unless-stopped"  # a crashed worker must come back, or its queue waits forever


def test_every_dockerfile_copies_existing_paths_and_runs_a_real_command():
    parser = build_parser()
    services = compose()["services"]
    dockerfiles = {name: REPO / svc["build"]["dockerfile"] for name, svc in services.items() if "build" in svc}
    assert set(p.name for p in dockerfiles.values()) == {p.name for p in (REPO / "docker").glob("Dockerfile.*")}
    for name, path in dockerfiles.items():
        assert path.is_file(), path
        ops = list(instructions(path))
        assert ops[0][0] == "FROM"
        if ops[0][1] == "base":
            assert services[name]["build"]["additional_contexts"]["base"] == "service:base"
        for op, rest in ops:
            if op == "COPY":
                *sources, _dest = shlex.split(rest)
                for src in sources:
                    assert (REPO / src).exists(), f"{path.name}: COPY {src} does not exist"
            if op == "ENTRYPOINT":
                argv = yaml.safe_load(rest)
                assert argv[0] == "puppeteer3d"
                parser.parse_args(argv[1:])  # exits (SystemExit) on an unknown command or option
            if op == "HEALTHCHECK" and "workers.tasks" in rest:
                assert (REPO / "workers" / "tasks.py").is_file()
    entry = {n: [v for o, v in instructions(p) if o == "ENTRYPOINT"] for n, p in dockerfiles.items()}
    for q in ("skeleton", "skin", "animate"):
        assert f'"--queue", "{q}"' in entry[f"worker-{q}"][0]
