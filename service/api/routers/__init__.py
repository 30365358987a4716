"""HTTP routers: thin adapters from requests to :class:`service.runtime.core.Den3dService` calls."""
