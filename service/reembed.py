"""Re-embed every stored original with the configured backbone and view fusion (after either
changes: ``DEN3D_BACKBONE``, an int8 ``DEN3D_BACKBONE_RUNTIME``, ``DEN3D_VIEW_FUSION``)."""

from __future__ import annotations

import logging

from sqlalchemy.orm import Session, sessionmaker

from models.errors import InvalidInputError
from models.views import ViewTriplet
from service.bootstrap import build_backbone
from service.kept_views import unpack_views
from service.settings import Settings
from storage import example_repository, job_repository, model_repository
from storage.features import encode_features

log = logging.getLogger("den3d.reembed")


def reembed_all(
    settings: Settings, sessions: sessionmaker[Session], *, batch_size: int = 64
) -> int:
    """Embed stored originals whose features are of another identity; queue a rebuild.

    ``sessions`` are bound to the service's (existing) database; the caller owns the engine.
    The re-embedded examples are marked not learned, so the next learn job (queued here) builds
    a fresh head on the new features; the old versions stay listed for the record but cannot be
    activated with this backbone.
    """
    backbone = build_backbone(settings)
    done = 0
    after: str | None = None
    while True:
        with sessions() as session:
            items = example_repository.examples_for_reembed(
                session, backbone.identity, batch_size, after_id=after
            )
        if not items:
            break
        after = items[-1].id
        triplets: list[tuple[str, ViewTriplet]] = []
        for item in items:
            try:
                views = unpack_views(item.views, item.views_media_type)
                triplets.append(
                    (
                        item.id,
                        ViewTriplet.from_images(
                            views,
                            image_size=settings.image_size,
                            colour=backbone.fusion.colour,
                        ),
                    )
                )
            except (InvalidInputError, ValueError, OSError) as exc:
                log.error("example %s: stored views unusable (%s); skipped", item.id, exc)
        if not triplets:
            continue
        feats = backbone.embed_triplets([t for _, t in triplets])
        with sessions.begin() as session:
            for (example_id, _), f in zip(triplets, feats, strict=True):
                example_repository.update_features(
                    session,
                    example_id,
                    encode_features(f),
                    int(f.shape[0]),
                    backbone.identity,
                    reset_learned=True,
                )
        done += len(triplets)
        log.info("re-embedded %d examples", done)
    if done:
        with sessions.begin() as session:
            active = model_repository.get_active(session)
            job_repository.enqueue_learn_job(session, active.version if active else None)
    return done
