"""deepfuse.skeleton's action names: hyphenated spellings name the same action."""

from __future__ import annotations

from deepfuse import skeleton


def test_action_spellings_with_hyphens_are_the_same_action():
    """:func:`skeleton.action_key` removes spaces, ``_`` and ``-`` (its docstring), so hyphenated
    spellings name the canonical Human3.6M action too: "Taking-Photo" is "TakingPhoto",
    "Walking-Together 2" (take number stripped first) is "WalkTogether"."""
    assert skeleton.action_key("Walk-Dog") == "walkdog"
    assert skeleton.action_key("Sitting - Down_x") == "sittingdownx"
    assert skeleton.h36m_action("Taking-Photo") == "TakingPhoto"
    assert skeleton.h36m_action("Walking-Together") == "WalkTogether"
    assert skeleton.action_of("Walking-Together 2") == "WalkTogether"
    assert skeleton.action_of("walk-dog", "h36m") == "WalkingDog"
