"""HTTP routers: thin adapters from requests to :class:`service.core.Den3dService` calls."""
