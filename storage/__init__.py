"""Persistence for den3d: SQLAlchemy tables, repositories and Alembic migrations.

``storage`` knows rows and bytes, never torch: a head arrives as ``bytes`` plus metadata and
features as float32 little-endian blobs (numpy arrays on the way out). It never imports
``service`` or ``models``.

Transaction convention
----------------------
Every repository function takes a :class:`sqlalchemy.orm.Session` as its first argument and
**never commits or rolls back**: the caller owns the unit of work, typically::

    with session_factory.begin() as session:      # commits on success, rolls back on error
        category = category_repository.get_or_create(session, "mug")
        example_repository.add_examples(session, category, rows)
        job = job_repository.enqueue_learn_job(session, base_version=None)

Functions that create rows flush, so generated ids are available before the commit. A few use a
SAVEPOINT internally (``get_or_create``, idempotency ``save``) so a lost race does not poison the
caller's transaction. The one documented exception is :class:`storage.rehearsal.DatabaseRehearsal`,
which the learner calls without a session and therefore opens (and closes, without writing) its
own short sessions from a session factory.

Job worker calls (claim, heartbeat, finish, requeue) should each be their own short unit of work,
committed at once, so other workers see the new state.

Lookups by id (``get_job``, ``get_version``, ``recognition_repository.get``) raise
:class:`storage.errors.NotFoundError`; lookups by natural key (``get_by_name``, idempotency
``get``) return ``None``.

Modules
-------
``db`` (engines, sessions, migrations), ``tables`` (ORM), ``errors``, ``features`` (blob codec),
``category_repository``, ``example_repository``, ``model_repository``, ``job_repository``,
``idempotency_repository``, ``recognition_repository``, ``rehearsal``.
"""
