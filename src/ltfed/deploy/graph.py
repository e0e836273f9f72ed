"""What an exported graph carries besides its nodes: ltfed's metadata entry (`METADATA_KEY`), read and
written on an ONNX ModelProto, and the one error export and quantisation raise (`ExportError`)."""

from __future__ import annotations

import json
from typing import Any

from ltfed.deploy.runtime import METADATA_KEY
from ltfed.errors import LtfedError


class ExportError(LtfedError):
    """A model that cannot be exported, or the export tools are missing."""


def require_deploy_extra(*modules: str) -> None:
    """Fail with one line naming the extra when an export/runtime dependency is missing."""
    for module in modules:
        try:
            __import__(module)
        except ImportError:
            raise ExportError(f"{module} is not installed: pip install 'ltfed[deploy]' "
                              f"(onnx, onnxscript, onnxruntime)") from None


def read_step_metadata(graph) -> dict[str, Any]:
    """The `METADATA_KEY` entry of an ONNX ModelProto, as a dict."""
    return json.loads(next(p.value for p in graph.metadata_props if p.key == METADATA_KEY))


def set_step_metadata(graph, metadata: dict[str, Any]) -> None:
    """Write (or replace) the `METADATA_KEY` entry of an ONNX ModelProto."""
    for entry in [p for p in graph.metadata_props if p.key == METADATA_KEY]:
        graph.metadata_props.remove(entry)
    entry = graph.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata)
