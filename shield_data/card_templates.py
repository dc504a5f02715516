"""Card templates (``dataset_card.md``, ``model_card.md``): one loader for the dataset and model cards."""

from __future__ import annotations

from importlib import resources


def card_template(name: str) -> str:
    """The text of card template ``name``, read from the package data ``shield_data/cards/``."""
    return resources.files("shield_data").joinpath("cards", name).read_text()
