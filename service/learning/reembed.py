"""Re-embed every stored original with the configured backbone and view fusion (after either
changes: ``DEN3D_BACKBONE``, an int8 ``DEN3D_BACKBONE_RUNTIME``, ``DEN3D_VIEW_FUSION``).

``den3d reembed`` runs it by hand; the learning worker runs :func:`reembed_examples` itself when
the active version reads another pipeline than its own (service/learning/upgrade.py).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from models.backbone import Backbone
from models.errors import InvalidInputError
from models.views import ViewTriplet
from service.bootstrap import build_backbone
from service.runtime.kept_views import unpack_views
from service.settings import Settings
from storage import example_repository, job_repository, model_repository
from storage.example_repository import ReembedItem
from storage.features import encode_features

log = logging.getLogger("den3d.reembed")


def embed_kept(
    items: Sequence[ReembedItem], backbone: Backbone, *, image_size: int
) -> tuple[list[str], np.ndarray]:
    """(ids, features) of the examples whose kept views decode, through ``backbone``'s fusion;
    an example whose views do not decode is logged and left out."""
    ids: list[str] = []
    triplets: list[ViewTriplet] = []
    for item in items:
        try:
            views = unpack_views(item.views, item.views_media_type)
            triplet = ViewTriplet.from_images(
                views, image_size=image_size, colour=backbone.fusion.colour
            )
        except (InvalidInputError, ValueError, OSError) as exc:
            log.error("example %s: stored views unusable (%s); skipped", item.id, exc)
            continue
        ids.append(item.id)
        triplets.append(triplet)
    if not triplets:
        return [], np.empty((0, backbone.feature_dim), dtype=np.float32)
    return ids, backbone.embed_triplets(triplets)


def reembed_examples(
    settings: Settings,
    sessions: sessionmaker[Session],
    backbone: Backbone,
    *,
    batch_size: int = 64,
) -> int:
    """Embed the stored originals whose features are of another identity with ``backbone``;
    each batch commits on its own (an interrupted pass goes on where it stopped). The examples
    are marked not learned, so the next head learns them. Returns how many were re-embedded."""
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
        ids, feats = embed_kept(items, backbone, image_size=settings.image_size)
        if not ids:
            continue
        with sessions.begin() as session:
            for example_id, f in zip(ids, feats, strict=True):
                example_repository.update_features(
                    session,
                    example_id,
                    encode_features(f),
                    int(f.shape[0]),
                    backbone.identity,
                    reset_learned=True,
                )
        done += len(ids)
        log.info("re-embedded %d examples", done)
    return done


def reembed_all(
    settings: Settings, sessions: sessionmaker[Session], *, batch_size: int = 64
) -> int:
    """Embed stored originals whose features are of another identity; queue a rebuild.

    ``sessions`` are bound to the service's (existing) database; the caller owns the engine.
    The re-embedded examples are marked not learned, so the next learn job (queued here) builds
    a fresh head on the new features; the old versions stay listed for the record but cannot be
    activated with this backbone.
    """
    done = reembed_examples(settings, sessions, build_backbone(settings), batch_size=batch_size)
    if done:
        with sessions.begin() as session:
            active = model_repository.get_active(session)
            job_repository.enqueue_learn_job(session, active.version if active else None)
    return done
