"""One name per encoder across commands: the cache feature name (`vjepa2`, `dinov2`).

`extract --encoder` picks weights by preset (`vjepa2-tiny`, `vjepa2-vitg-384`, ...); everywhere an
encoder's *features* are chosen (`train --aux`, `params --aux`, `probe`), its name is the feature
name the cache stores them under. Preset names given there still work, with a warning.

    feature_name("vjepa2-tiny")      # -> "vjepa2", warns: use --aux vjepa2
    feature_names(["both"])          # -> ["vjepa2", "dinov2"], warns: use --aux vjepa2 --aux dinov2
    did_you_mean("vlm-groot", ["vlm-tiny", "vlm-groot-n1.5"])   # -> " (did you mean vlm-groot-n1.5?)"
"""

from __future__ import annotations

import difflib
import sys
from collections.abc import Iterable

# The cache feature name of each encoder preset (its model family).
PRESET_FEATURES: dict[str, str] = {
    "vjepa2-tiny": "vjepa2",
    "vjepa2-vitg-384": "vjepa2",
    "dinov2-tiny": "dinov2",
    "dinov2-reg-tiny": "dinov2",
    "dinov2-giant": "dinov2",
}
ENCODER_FEATURES: tuple[str, ...] = ("vjepa2", "dinov2")
# Old `params --aux` choices that named several encoders at once.
FEATURE_ALIASES: dict[str, tuple[str, ...]] = {"both": ENCODER_FEATURES}


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """' (did you mean X?)' for the closest of `choices`, or '' when none is close."""
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.5)
    return f" (did you mean {close[0]}?)" if close else ""


def feature_name(name: str, flag: str = "--aux") -> str:
    """The feature name for `name`: itself, or the family of a preset name (with a warning)."""
    if name in PRESET_FEATURES:
        feature = PRESET_FEATURES[name]
        print(
            f"warning: {flag} {name} names an encoder preset; its features are {flag} {feature}",
            file=sys.stderr,
        )
        return feature
    return name


def feature_names(names: Iterable[str], flag: str = "--aux") -> list[str]:
    """Each of `names` as an encoder feature name, without repeats; preset names and aliases
    (`both`) are accepted with a warning, anything else is a UserError with the closest name."""
    from pvi_pipeline.errors import UserError

    out: list[str] = []
    for name in names:
        if name in FEATURE_ALIASES:
            features = FEATURE_ALIASES[name]
            use = " ".join(f"{flag} {f}" for f in features)
            print(f"warning: {flag} {name} is an old name; use {use}", file=sys.stderr)
        else:
            features = (feature_name(name, flag),)
        for feature in features:
            if feature not in ENCODER_FEATURES:
                raise UserError(
                    f"{flag} {name!r} is not an encoder feature ({', '.join(ENCODER_FEATURES)})"
                    f"{did_you_mean(name, ENCODER_FEATURES)}"
                )
            if feature not in out:
                out.append(feature)
    return out
