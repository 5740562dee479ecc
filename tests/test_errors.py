"""Stage errors name parameters; the CLI shows them as its flags."""
from __future__ import annotations

import pytest

from handpipe.pipeline import errors as perr
from handpipe.schemas.errors import HandpipeError, InputError, SchemaError, TooManyBadRows


def test_pipeline_errors_are_the_schema_errors():
    assert perr.HandpipeError is HandpipeError and perr.InputError is InputError
    assert perr.TooManyBadRows is TooManyBadRows and perr.SchemaError is SchemaError
    assert issubclass(SchemaError, HandpipeError) and issubclass(SchemaError, ValueError)


def test_cli_message_shows_parameters_as_flags():
    e = HandpipeError("n_components=30: expected 1..24 (the number of joints)", param="n_components")
    assert perr.cli_message(e) == "--components=30: expected 1..24 (the number of joints)"
    e = HandpipeError("standardize=True: constant joint(s) ['a'] (drop them with `joints`)", param=("standardize", "joints"))
    assert perr.cli_message(e) == "--standardize=True: constant joint(s) ['a'] (drop them with --joints)"
    e = InputError.at("f.csv", 3, "a `rate` (Hz)", "neither", "add `rate`", param="rate")
    assert perr.cli_message(e) == "f.csv:3: expected a --rate (Hz), found neither (add --rate)"
    # only the named parameter, only as name=value or `name`: other words stay
    e = HandpipeError("cv=subject: 1 subject; rank_cv=2 and cv stays", param="cv")
    assert perr.cli_message(e) == "--cv=subject: 1 subject; rank_cv=2 and cv stays"
    assert perr.cli_message(HandpipeError("two\n  lines")) == "two lines"


def test_stage_errors_name_parameters_not_flags():
    from handpipe.stages.ranking import n_components_for
    from handpipe.stages.synergies import Synergies

    with pytest.raises(HandpipeError, match=r"^variance_threshold=2: expected") as ei:
        n_components_for([1.0, 0.5], variance_threshold=2)
    assert perr.cli_message(ei.value).startswith("--variance-threshold=2: expected")
    import numpy as np

    with pytest.raises(HandpipeError, match=r"^n_components=9: expected 1..3") as ei:
        Synergies(n_components=9).fit(np.random.default_rng(0).normal(size=(20, 3)))
    assert perr.cli_message(ei.value).startswith("--components=9:")
