"""The documentation covers the public API and its pages exist."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

import omm_pem

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_every_public_name_is_in_the_api_pages():
    text = (DOCS / "api.md").read_text()
    missing = [name for name in omm_pem.__all__ if not re.search(rf"\b{re.escape(name)}\b", text)]
    assert not missing, f"not in docs/api.md: {missing}"


def test_every_page_in_the_nav_exists():
    config = yaml.load((DOCS.parent / "mkdocs.yml").read_text(), Loader=yaml.BaseLoader)

    def pages(node):
        if isinstance(node, str):
            yield node
        elif isinstance(node, list):
            for item in node:
                yield from pages(item)
        elif isinstance(node, dict):
            for value in node.values():
                yield from pages(value)

    for page in pages(config["nav"]):
        assert (DOCS / page).is_file(), page
