"""The API repeats the unlearning method names (importing the registry would import torch); they must be the
registry's exactly, or the API would accept a method the worker cannot run (or refuse one it can)."""

from rff_core.unlearning import available_methods
from service.api.schemas import UNLEARNING_METHODS


def test_api_method_names_are_the_registry() -> None:
    assert sorted(UNLEARNING_METHODS) == sorted(available_methods())
