"""`pano3d serve`, `pano3d submit` and `pano3d keys` (registered in pipeline.cli.COMMAND_MODULES).

Only argparse here: the service and client modules load when the command runs.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from service.env import DEFAULT_DATA_DIR, ENV_PREFIX

DEFAULT_SERVER = "http://127.0.0.1:8000"


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "serve",
        help="run the web service: API, a worker and (if needed) an embedded Redis",
        description="Run the API (uvicorn), a Celery worker process and - when no Redis URL is "
        "given or it is not reachable - an embedded Redis, with local storage in the "
        "data directory. Ctrl-C or SIGTERM stops everything.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path(os.environ.get(ENV_PREFIX + "DATA_DIR", DEFAULT_DATA_DIR)),
        help=f"storage, work areas and embedded Redis (default ${ENV_PREFIX}DATA_DIR or {DEFAULT_DATA_DIR})",
    )
    p.add_argument(
        "--redis-url",
        default=os.environ.get(ENV_PREFIX + "REDIS_URL"),
        help=f"Redis to use (default ${ENV_PREFIX}REDIS_URL; embedded when unset or unreachable)",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes, i.e. jobs run at once (default 1)")
    p.add_argument(
        "--api-workers",
        type=int,
        default=1,
        help="API (uvicorn) processes sharing the port (default 1; about one per core left to the API, "
        "see docs/service.md, 'Concurrency')",
    )
    p.add_argument(
        "--keys-file",
        type=Path,
        help=f"API keys file (default ${ENV_PREFIX}KEYS_FILE; without keys the service only listens on localhost)",
    )
    p.add_argument(
        "--api-only",
        action="store_true",
        help="run the API alone, against the Redis of --redis-url (workers run elsewhere)",
    )
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument(
        "--allow-root",
        action="store_true",
        default=os.environ.get(ENV_PREFIX + "ALLOW_ROOT") == "1",
        help=f"run even as root (default: refuse; also ${ENV_PREFIX}ALLOW_ROOT=1); the worker writes "
        "files for every job, so run it as an ordinary user where you can",
    )
    p.set_defaults(func=_serve)

    k = sub.add_parser(
        "keys",
        help="API keys for the service",
        description="`pano3d keys create` prints a new API key on its first line (give it to the "
        "client; it is not stored anywhere) and on its second the line to append to the "
        "keys file: `pano3d keys create --name alice | tee /dev/stderr | tail -n 1 "
        ">> keys.txt` shows both and appends the second.",
    )
    ks = k.add_subparsers(dest="keys_command", required=True)
    c = ks.add_parser("create", help="print a new key and its keys-file line")
    c.add_argument("--name", help="who or what the key is for (letters, digits, _ . -; default key-<id>)")
    c.set_defaults(func=_keys_create)

    s = sub.add_parser(
        "submit",
        help="send a panorama, scene or prompt to a running service",
        description="Submit a job to `pano3d serve` (or any deployment); --wait follows its progress.",
    )
    s.add_argument("source", nargs="?", help="panorama image, scene folder, or scene zip")
    m = s.add_mutually_exclusive_group()
    m.add_argument("--masks", help="folder of <instance>.png masks")
    m.add_argument("--boxes", help="box prompts JSON {instance: [x0, y0, x1, y1]}")
    m.add_argument("--label-map", dest="label_map", help="instance label map PNG")
    m.add_argument("--coco", help="COCO RLE masks JSON")
    s.add_argument("--labels", help="labels JSON for --label-map")
    s.add_argument("--depth", help="ray-length depth (16-bit PNG mm, .npy, .exr)")
    s.add_argument("--prompt", help="text to scene: an English room description instead of a panorama")
    s.add_argument("--seed", type=int, default=0, help="seed of the text-to-scene room (default 0)")
    s.add_argument("--size", type=int, default=512, help="text-to-scene panorama height (default 512)")
    s.add_argument("--options", help="pipeline config overrides as JSON, e.g. '{\"seed\": 1}'")
    s.add_argument(
        "--server",
        default=os.environ.get(ENV_PREFIX + "SERVER", DEFAULT_SERVER),
        help=f"service URL (default ${ENV_PREFIX}SERVER or {DEFAULT_SERVER})",
    )
    s.add_argument(
        "--api-key",
        default=os.environ.get(ENV_PREFIX + "API_KEY"),
        help=f"API key, sent as 'Authorization: Bearer' (default ${ENV_PREFIX}API_KEY)",
    )
    s.add_argument("--wait", action="store_true", help="follow the progress until the job ends")
    s.add_argument("--out", help="download the results into this folder (implies --wait)")
    s.set_defaults(func=_submit)


def _serve(args: argparse.Namespace) -> int:
    from api.serve import check_user, serve

    check_user(args.allow_root)
    return serve(
        args.host,
        args.port,
        args.data_dir,
        args.redis_url,
        args.workers,
        args.log_level,
        args.keys_file,
        args.api_only,
        args.api_workers,
    )


def _keys_create(args: argparse.Namespace) -> int:
    from api.keys import hash_line, new_key

    key = new_key()
    line = hash_line(key, args.name or f"key-{key.split('_')[1]}")
    print(key)
    print(line)
    return 0


def _submit(args: argparse.Namespace) -> int:
    from api.client import submit

    return submit(args)
