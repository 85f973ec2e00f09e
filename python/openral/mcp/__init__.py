"""The MCP door: an LLM agent speaking the Model Context Protocol drives the skill runner.

``openral mcp`` (see :mod:`openral.cli.mcp`) owns a camera bus and a
:class:`~openral.skills.SkillRunner` and serves :func:`build_server` over stdio (the default) or
streamable HTTP on 127.0.0.1. Needs the ``mcp`` extra (``pip install 'openral[mcp]'``).
"""

from __future__ import annotations

from openral.mcp.server import RESOURCES, build_server, serve_http, serve_stdio

__all__ = ["RESOURCES", "build_server", "serve_http", "serve_stdio"]
