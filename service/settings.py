"""One settings class for every den3d process (API, worker, CLI), read from ``DEN3D_*`` env vars."""

from __future__ import annotations

import ipaddress
from functools import cached_property
from typing import Any, Literal

from pydantic import (
    Field,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, SettingsConfigDict

from models.limits import DEFAULT_MAX_POINTS, DEFAULT_MIN_POINTS

ROLES = ("read", "teach", "admin")
#: A key must resist guessing: 16 characters from 8 or more distinct symbols is >= 48 bits even
#: for the smallest alphabet allowed, and token_urlsafe(24) gives 192.
MIN_KEY_LENGTH = 16
MIN_KEY_DISTINCT = 8


class Settings(BaseSettings):
    """Validated at start-up; a bad value stops the process with a message naming its
    environment variable (:func:`load_settings`)."""

    # hide_input_in_errors: a bad value is named by its field, never echoed (it may be a key or
    # a database URL with a password in it).
    model_config = SettingsConfigDict(
        env_prefix="DEN3D_", extra="ignore", frozen=True, hide_input_in_errors=True
    )

    # Server: where ``den3d serve`` listens and the database every process shares.
    host: str = "127.0.0.1"
    """Address ``den3d serve`` binds to."""
    port: int = Field(8000, ge=1, le=65535)
    """Port ``den3d serve`` binds to."""
    database_url: str = "sqlite:///./var/den3d.db"
    """SQLAlchemy URL: SQLite (default, one machine) or postgresql+psycopg://... (a fleet)."""
    serve_stale_on_db_error: bool = True
    """Keep answering recognize from the loaded head while the database is unreachable."""

    # Auth: API keys and their roles, open access (loopback only), the brake on guessing keys.
    api_keys: SecretStr = SecretStr("")
    """Comma-separated ``role:key`` pairs; roles read < teach < admin (``read:K1,admin:K3``).
    Each key: at least 16 characters, 8 of them distinct (``secrets.token_urlsafe(24)``)."""
    auth_disabled: bool = False
    """Run without any key check. Only for local development; refused off loopback."""
    auth_failures_per_minute: int = Field(30, ge=1)
    """Failed key checks one client address may make in a minute before it gets 429 for the rest
    of that minute (guessing keys online)."""

    @field_validator("api_keys")
    @classmethod
    def _keys(cls, v: SecretStr) -> SecretStr:
        spec = v.get_secret_value()
        if spec and not parse_api_keys(spec):
            # ",", " , " or ",,,": someone meant to configure keys; never read that as "open".
            raise ValueError("DEN3D_API_KEYS is set but holds no 'role:key' entry")
        return v

    @model_validator(mode="after")
    def _loopback_without_keys(self) -> Settings:
        if self.auth_disabled and not is_loopback(self.host):
            raise ValueError(
                f"DEN3D_AUTH_DISABLED=true is only allowed on a loopback host, not {self.host!r}"
            )
        # Decided on the parsed key set, never on the raw string.
        if not self.keys and not self.auth_disabled and not is_loopback(self.host):
            raise ValueError(
                f"no DEN3D_API_KEYS configured: refusing to serve on non-loopback {self.host!r}"
            )
        return self

    # Backbone: how three views become one feature vector, and how recognize calls share it.
    backbone: str = "efficientnet-lite0"
    """Feature extractor spec: efficientnet-lite0 | mobilenet-v2:/path.pth | vgg16:/path.pth."""
    image_size: int = 128
    """Side of the stacked-view input in pixels (multiple of 32, paper: 128)."""
    torch_threads: int | None = Field(None, ge=1)
    """Torch intra-op threads per process (None: torch's default)."""
    backbone_runtime: Literal[
        "eager",
        "channels-last",
        "torchscript",
        "compile",
        "onnxruntime",
        "onnxruntime-int8-dynamic",
        "onnxruntime-int8-static",
        "openvino",
        "openvino-bf16",
        "auto",
    ] = "onnxruntime"
    """How the backbone runs on CPU (``den3d bench backbone`` compares them; docs/benchmarks.md).
    onnxruntime and openvino: same features as torch to ~1e-5; int8 ones and openvino-bf16
    change the feature identity (heads must be re-learned after ``den3d reembed``); auto:
    openvino-bf16 where the CPU computes bfloat16, else onnxruntime (models.backbone.
    resolve_runtime), so name one runtime for a fleet of unlike machines."""
    view_fusion: Literal[
        "stacked",
        "per-view-mean",
        "per-view-max",
        "per-view-mean-colour",
        "per-view-max-colour",
    ] = "per-view-max-colour"
    """How the three views reach the backbone (models/fusion.py): ``stacked`` is the paper's
    (three grey views as one image, one pass); ``per-view-*`` embeds each view (grey, or its
    colour) in one batched call of three and pools the features (mean or max). Part of the
    feature identity: a store whose active version was learned under another fusion keeps
    answering with it while the worker re-embeds the kept originals
    (docs/operations.md, "Upgrading to a new feature pipeline")."""
    batch_max_size: int = Field(8, ge=0, le=256)
    """Most concurrent recognize triplets embedded in one backbone call (0 or 1: no batching)."""
    batch_max_wait_ms: float = Field(5.0, ge=0.0, le=1000.0)
    """Longest a recognize waits for others to share its backbone call; only waits while
    recent traffic was concurrent, so a lone client never waits (0: never wait)."""

    @field_validator("image_size")
    @classmethod
    def _image_size(cls, v: int) -> int:
        if v < 32 or v > 1024 or v % 32:
            raise ValueError("DEN3D_IMAGE_SIZE must be a multiple of 32 between 32 and 1024")
        return v

    # Learning: the DEN head's hyper-parameters and what one learning task trains on.
    # (_den_options reads den_preset and learn_seed from info.data: they stay above den_options.)
    den_preset: Literal["fast", "paper"] = "fast"
    """Hyper-parameter preset of the head: bounded-cost 'fast' or the reference 'paper' values."""
    learn_seed: int = 0
    """Seed of head initialisation and of rehearsal sampling (plus the task number)."""
    den_options: str = ""
    """A JSON object of head hyper-parameters applied over ``den_preset`` for new heads, keys
    the fields of ``models.den.DenHyperParams`` (``{"hidden": [512, 256], "tau": 0}``: a head of
    that size that never expands); empty: the preset as it is (service/learning/den_options.py)."""
    replay_categories: int = Field(128, ge=0, le=1_000_000)
    """Once the head knows more than this many categories, a learning task replays (and trains
    the output rows of) only this many old ones: half the nearest to what is taught, half at
    random; every other category keeps its output rows bitwise and shares the hidden layers. A
    task's cost then stops growing with the categories (0: replay every old category, as the
    paper; models/den/params.py ``replay_categories``)."""
    refit_rows_per_category: int = Field(64, ge=1, le=10_000)
    """Training rows a category touched by a merge or an example's deletion is re-fitted on."""

    @field_validator("den_options")
    @classmethod
    def _den_options(cls, v: str, info: ValidationInfo) -> str:
        if v.strip() and "den_preset" in info.data:  # (a bad preset is reported on its own)
            from service.learning.den_options import hyper_parameters  # loads torch: only when set

            hyper_parameters(info.data["den_preset"], info.data.get("learn_seed", 0), v)
        return v

    # Versions: how a candidate is scored and gated before it goes live; following and retention.
    holdout_every: int = Field(5, ge=0, le=1000)
    """Every this-many-th example of a category (the 5th, 10th, ...) is held out: no version
    trains on it, and candidates are scored on it (0: hold nothing out, gate nothing)."""
    heldout_per_category: int = Field(50, ge=1, le=10_000)
    """Newest held-out rows per category a candidate is scored on (bounds the worker's cost)."""
    promotion_policy: Literal["auto", "manual"] = "auto"
    """``auto``: a new version goes live unless its old categories' held-out accuracy drops by
    more than ``promotion_max_old_drop`` points (then it is held); ``manual``: every version
    taught by clients stays a candidate until an admin activates it. Admin changes (forget,
    rename, merge) always go live."""
    promotion_max_old_drop: float = Field(5.0, ge=0.0, le=100.0)
    """Points of held-out accuracy on the old categories a new version may lose (auto)."""
    promotion_min_lost_rows: int = Field(2, ge=1, le=1000)
    """...and only a loss of at least this many held-out rows (rows the active version got
    right and the candidate gets wrong, net of the reverse) holds: one row of a small held-out
    set is noise, not evidence."""
    promotion_lookalike_share: float = Field(0.5, ge=0.0, lt=1.0)
    """``auto`` also holds a version when more than this share of a category's new examples
    *look like* one other category to the active version, before it learns them (the evidence
    a teach of one triplet has; service/learning/gating.py ``look_alikes``, docs/gate.md): the same
    object under a second name, or views taught under the wrong label."""
    promotion_lookalike_min_confidence: float = Field(0.0, ge=0.0, le=1.0)
    """A new example looks like another category only when the active head answers it with
    at least this probability (0: any answer; ``den3d bench gate`` found the novelty margin
    below decides alone on its dev categories, docs/gate.md)."""
    promotion_lookalike_max_novelty: float = Field(1.0, gt=0.0, le=10.0)
    """...and its novelty score is at most this multiple of the active version's novelty
    threshold (1: known, as recognize answers it; lower: known by a margin, fewer new objects
    held and fewer mislabelled views; docs/gate.md has the rates of each, measured with
    ``den3d bench gate``)."""
    shadow_fraction: float = Field(0.0, ge=0.0, le=1.0)
    """Share of live recognitions an API process also answers with the newest candidate or held
    version, on the recognition writer thread (off the request path); 0: no shadow scoring."""
    version_poll_s: float = Field(0.5, gt=0.0, le=10.0)
    """How often an API process checks the active version (swaps within this time)."""
    version_keep_weights: int = Field(30, ge=0, le=1_000_000)
    """Retention: the worker keeps the weights of the newest this-many versions, the active
    one, the pinned ones and those waiting for an admin (held, candidate); older versions keep
    their record but their head and novelty blobs are emptied, so they can no longer be
    activated (0: keep every version's weights). A version grows with the categories (about
    27 MB at 1,000), so without a bound teaching one by one grows the database quadratically."""

    # Novelty: when recognize answers ``known: false``.
    rejection_threshold: float = Field(0.5, ge=0.0, le=1.0)
    """For versions without a novelty model (learned before it existed): confidence below this
    answers ``known: false``."""
    novelty_target_rate: float = Field(0.05, gt=0.0, lt=0.5)
    """False-unknown rate each version's novelty threshold is calibrated to: the share of new
    views of taught categories that recognize calls unknown (models/novelty.py)."""
    novelty_kind: Literal["knn", "ncm"] = "knn"
    """Novelty score: 1 - the largest cosine to a banked example (knn) or to a class mean (ncm)."""
    novelty_calibration: Literal["split", "leave-one-out"] = "split"
    """How a version's threshold is calibrated on its banked examples: ``split`` when a new
    example of a taught category is mostly a new viewpoint of a taught object (a robot showing
    the same objects from new sides), ``leave-one-out`` when it is mostly a new instance (many
    different mugs per category). See docs/novelty.md."""
    novelty_bank_per_category: int = Field(16, ge=1, le=1024)
    """Examples per category a version's novelty model keeps. Its calibration costs
    (categories x this)^2 x 1280 multiply-adds per learned version: 16 at 100 categories is
    ~0.1 s of the worker and 0.3 ms per recognize (32: 0.46 s and 0.6 ms)."""

    # Recognitions: what is kept of each answer for ``correct``, and for how long.
    recognition_keep_originals_max_bytes: int = Field(256 * 1024, ge=0)
    """A recognition keeps the client's encoded views as they came when together they are at
    most this big (no encoding on the writer thread; ``correct`` by id then stores originals a
    new backbone can re-embed); larger ones, and point clouds, keep the S x 3S grey montage of
    the preprocessed views. 0: always the montage."""
    recognition_ttl_s: int = Field(24 * 3600, ge=60)
    """How long a recognition's features are kept for ``correct``."""
    recognition_keep: int = Field(10_000, ge=10)
    """How many recent recognitions are kept at most."""
    recognition_write_behind: bool = True
    """Store recognitions on a background thread after answering
    (service/runtime/recognition_log.py;
    ~3 ms off every recognize). A crash then loses at most the last few milliseconds of
    recognitions, whose ids ``correct`` answers with 404 (resend the views). False, or
    ``serve_stale_on_db_error`` false: stored before the answer."""

    # Load: recognitions in flight and requests per key an API process accepts.
    recognize_max_in_flight: int = Field(32, ge=0, le=100_000)
    """Recognitions (batch items count one each) an API process works on at once; the next
    is answered 503 with Retry-After at once instead of queueing (0: no limit)."""
    recognize_latency_budget_ms: float = Field(0.0, ge=0.0, le=600_000.0)
    """A recognize is refused (503 + Retry-After, at once) when the work in flight ahead of it
    plus its own would take longer than this, at the recently measured cost of one recognition
    in flight; a request that finds nothing in flight is always served (0: no budget, only
    ``recognize_max_in_flight``)."""
    rate_limit_per_key: float = Field(0.0, ge=0.0, le=1_000_000.0)
    """Requests per second one API key may make to the routes that check a key (in open mode: all
    local clients together); the excess is answered 429 with Retry-After before the body is
    read. Per API process. 0: no limit."""
    rate_limit_burst: int = Field(0, ge=0, le=1_000_000)
    """Requests one key may make at once above ``rate_limit_per_key`` after being idle (the token
    bucket's size). 0: one second's worth of the rate (at least 1)."""

    # Request limits: the size of what one request may carry (413 / 422).
    max_body_bytes: int = Field(25 * 1024 * 1024, ge=1024)
    """Largest request body accepted (413 above)."""
    max_image_bytes: int = Field(10 * 1024 * 1024, ge=1024)
    """Largest single encoded image accepted."""
    max_image_pixels: int = Field(2_097_152, ge=1024)
    """Most pixels decoded for one view (width x height; 2 MP holds a 1920x1080 frame), checked
    on the header before any pixel is decoded. A JPEG over it is decoded at 1/2, 1/4 or 1/8
    scale to fit (libjpeg's DCT scaling); a PNG over it, or a JPEG still over it at 1/8, is
    refused with 422. Views become ``image_size`` (128) pixels a side, so more buys nothing:
    three all-zero 4000x4000 PNGs (46 KB each) cost 1.4 s and 220 MB of decoding."""
    max_batch_pixels: int = Field(50_331_648, ge=1024)
    """Most pixels one ``/v1/recognize/batch`` request may decode, all views together (counted
    from the headers as for ``max_image_pixels``; the default holds 16 triplets of 1 MP views).
    Items past it are answered with their own 422 and not decoded."""
    max_batch_items: int = Field(16, ge=1, le=256)
    """Most objects one ``POST /v1/recognize/batch`` may carry (422 above)."""
    max_examples_per_request: int = Field(64, ge=1)
    """Most view triplets one teach request may carry."""
    max_top_k: int = Field(20, ge=1)
    """Largest ``top_k`` a recognize may ask for."""
    min_view_side: int = Field(16, ge=1, le=1024)
    """Smallest width or height of a view in pixels (422 below): a 1x1 view carries nothing and
    would be scaled up 128 times."""
    max_view_aspect: float = Field(8.0, ge=1.0)
    """Largest width/height (or height/width) ratio of a view (422 above): a 4000x16 strip
    fitted into a square leaves the object a line a pixel high."""
    min_cloud_points: int = Field(DEFAULT_MIN_POINTS, ge=4)
    """Fewest points a point-cloud request may carry (422 below): fewer give no stable frame."""
    max_cloud_points: int = Field(DEFAULT_MAX_POINTS, ge=32)
    """Most points a point-cloud request may carry (413 above); bounds projection work."""

    @model_validator(mode="after")
    def _cloud_limits(self) -> Settings:
        if self.min_cloud_points > self.max_cloud_points:
            raise ValueError("DEN3D_MIN_CLOUD_POINTS must not exceed DEN3D_MAX_CLOUD_POINTS")
        return self

    # HTTP: uvicorn's parser and loop, connection deadlines and bounds, proxies, TLS.
    http_impl: Literal["auto", "httptools", "h11"] = "auto"
    """uvicorn's HTTP parser (auto: httptools, installed with den3d; h11 is pure Python)."""
    event_loop: Literal["auto", "uvloop", "asyncio"] = "auto"
    """uvicorn's event loop (auto: uvloop where installed)."""
    max_header_bytes: int = Field(32 * 1024, ge=1024, le=1024 * 1024)
    """Largest request line + headers, in bytes, under either parser (431 and close above)."""
    header_timeout_s: float = Field(10.0, gt=0.0, le=300.0)
    """Longest a connection may take, from its accept or a request's first byte, to send the
    complete request headers (408 and close after; a connection that sent nothing is closed)."""
    body_timeout_s: float = Field(60.0, gt=0.0, le=3600.0)
    """Longest a request body may take, from the end of its headers to its last byte (408 and
    close after): a whole-body deadline, so a trickled body is cut too. 25 MB in 60 s needs
    ~3.4 Mbit/s; raise it for slow uplinks."""
    body_idle_timeout_s: float = Field(10.0, gt=0.0, le=3600.0)
    """Longest wait for the next byte of a request body (408 and close after): a body that
    stalls is cut long before ``body_timeout_s``, so a connection that announced a body and
    sent one byte of it holds its descriptor for seconds, not a minute."""
    keep_alive_timeout_s: int = Field(5, ge=1, le=300)
    """An idle kept-alive connection is closed after this many seconds without a new request."""
    max_connections: int = Field(1024, ge=1, le=1_000_000)
    """Most open client connections per API process; the next is answered 503 and closed at
    once. Start-up raises the open-files soft limit to the hard one and lowers this (with a
    warning) when the descriptor table could not hold it."""
    trusted_proxies: str = ""
    """Comma-separated addresses or networks (``10.0.0.5,10.1.0.0/16``) whose
    ``X-Forwarded-For`` / ``X-Forwarded-Proto`` are believed; empty: proxy headers ignored."""
    tls_certfile: str | None = None
    """PEM certificate chain: ``den3d serve`` terminates TLS itself (set with ``tls_keyfile``)."""
    tls_keyfile: str | None = None
    """PEM private key of ``tls_certfile`` (unencrypted; keep it readable by den3d only)."""

    @field_validator("trusted_proxies")
    @classmethod
    def _proxies(cls, v: str) -> str:
        for item in (p.strip() for p in v.split(",")):
            if not item:
                continue
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(
                    f"DEN3D_TRUSTED_PROXIES entries are IP addresses or networks, not {item!r}"
                ) from None
        return v

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if bool(self.tls_certfile) != bool(self.tls_keyfile):
            raise ValueError(
                "DEN3D_TLS_CERTFILE and DEN3D_TLS_KEYFILE go together: set both (TLS) or neither"
            )
        return self

    # Worker: the learning worker, its jobs, liveness and supervision by ``den3d serve``.
    start_worker: bool = True
    """``den3d serve`` also starts one learning worker process (and restarts it when it dies)."""
    worker_poll_s: float = Field(0.25, gt=0.0, le=10.0)
    """How often an idle worker looks for a queued job."""
    worker_nice: int = Field(10, ge=0, le=19)
    """Scheduling niceness the learning worker adds to itself, so that on few cores recognize
    requests get the CPU first and learning uses what is left (0: same priority)."""
    job_lease_s: float = Field(60.0, ge=2.0)
    """A running job whose worker stops heart-beating for this long is re-queued."""
    job_max_attempts: int = Field(3, ge=1)
    """Attempts before a job is marked failed."""
    teach_wait_timeout_s: float = Field(120.0, gt=0.0)
    """Longest ``?wait=true`` blocks before answering 202 with the job still running."""
    worker_heartbeat_s: float = Field(5.0, gt=0.0, le=60.0)
    """How often every learning worker, idle or busy, records in the database that it is alive."""
    worker_stale_s: float = Field(20.0, gt=0.0, le=3600.0)
    """A worker whose last heartbeat is older than this no longer counts as alive (``/readyz``
    ``learning.workers_alive``, ``den3d_learning_workers_alive``); keep it a few heartbeats."""
    worker_restart_backoff_s: float = Field(1.0, gt=0.0, le=60.0)
    """First delay before ``den3d serve`` restarts a worker that exited; it doubles with each
    crash inside ``worker_restart_window_s`` (a worker that cannot start does not spin)."""
    worker_restart_backoff_max_s: float = Field(30.0, gt=0.0, le=600.0)
    """Longest delay between two restarts of the supervised worker."""
    worker_restart_max_crashes: int = Field(5, ge=1, le=100)
    """Crashes within ``worker_restart_window_s`` after which ``den3d serve`` gives up restarting
    its worker: logged as an error and shown in ``/readyz`` (learning degraded) and
    ``/metrics``; recognize keeps working, queued jobs wait for a worker."""
    worker_restart_window_s: float = Field(300.0, gt=0.0)
    """The window ``worker_restart_max_crashes`` counts crashes in."""

    @model_validator(mode="after")
    def _worker_liveness(self) -> Settings:
        if self.worker_stale_s < 2 * self.worker_heartbeat_s:
            # One late beat (a busy database, a loaded machine) must not read as a dead worker.
            raise ValueError("DEN3D_WORKER_STALE_S must be at least twice DEN3D_WORKER_HEARTBEAT_S")
        if self.worker_restart_backoff_max_s < self.worker_restart_backoff_s:
            raise ValueError(
                "DEN3D_WORKER_RESTART_BACKOFF_MAX_S must not be below "
                "DEN3D_WORKER_RESTART_BACKOFF_S"
            )
        return self

    # Telemetry: logs, traces, and the learning-side numbers of ``/metrics`` and ``/readyz``.
    log_level: str = "info"
    """Log level of den3d and uvicorn."""
    otel_enabled: bool = False
    """Trace HTTP requests, SQL statements and worker jobs with OpenTelemetry (the
    ``den3d[otel]`` extra; service/observability/tracing.py). Off: nothing is imported or sent."""
    otel_exporter: Literal["otlp", "console"] = "otlp"
    """Where spans go when tracing is on: an OTLP/HTTP collector (endpoint, headers and service
    name from the standard ``OTEL_EXPORTER_OTLP_*`` / ``OTEL_SERVICE_NAME`` variables), or
    standard output (``console``)."""
    learning_refresh_s: float = Field(5.0, gt=0.0, le=300.0)
    """How often one background thread per API process reads the learning-side numbers
    (workers alive, queued jobs, job durations, rehearsal size) from the database for
    ``/metrics`` and ``/readyz``; a scrape or probe only reads that cache, never the database."""

    @cached_property
    def keys(self) -> dict[str, str]:
        """key -> role."""
        return parse_api_keys(self.api_keys.get_secret_value())

    @property
    def open_access(self) -> bool:
        """No key check at all (no keys configured, or auth explicitly disabled)."""
        return self.auth_disabled or not self.keys


ENV_PREFIX = "DEN3D_"


class SettingsError(ValueError):
    """Settings that do not validate; the message names each bad variable (never its value)."""


def env_name(field: str) -> str:
    """The environment variable that sets ``field`` (``view_fusion`` -> ``DEN3D_VIEW_FUSION``)."""
    return f"{ENV_PREFIX}{field.upper()}"


def describe_errors(exc: ValidationError) -> str:
    """One line per problem, each naming the variable an operator sets, not the field."""
    lines = []
    for error in exc.errors(include_url=False, include_input=False):
        loc = error.get("loc") or ()
        message = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
        variable = env_name(str(loc[0])) if loc else ""
        # a message that already begins with its variable (a validator's own) is not prefixed
        where = f"{variable}: " if variable and not message.startswith(variable) else ""
        lines.append(f"  {where}{message}")
    return "\n".join(lines)


def load_settings(**overrides: Any) -> Settings:
    """Settings from the environment and ``overrides`` (``None`` values are left out);
    :class:`SettingsError` names every variable that does not validate."""
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise SettingsError(describe_errors(exc)) from None


def parse_api_keys(spec: str) -> dict[str, str]:
    """Parse ``role:key,role:key`` into ``{key: role}``; raise ValueError naming the bad entry."""
    keys: dict[str, str] = {}
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            continue
        role, sep, key = item.partition(":")
        role = role.strip()
        key = key.strip()
        if not sep or role not in ROLES:
            raise ValueError(f"API key entries look like 'role:key' with role in {ROLES}")
        if len(key) < MIN_KEY_LENGTH or len(set(key)) < MIN_KEY_DISTINCT:
            raise ValueError(
                f"API keys must be at least {MIN_KEY_LENGTH} characters with at least "
                f"{MIN_KEY_DISTINCT} distinct ones (role {role}); generate one with "
                "python -c 'import secrets; print(secrets.token_urlsafe(24))'"
            )
        if key in keys:
            raise ValueError(f"the same API key is listed twice (role {role})")
        keys[key] = role
    return keys


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
