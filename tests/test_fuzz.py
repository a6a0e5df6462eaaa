"""Property-based fuzz suite over the public constructors, ``sreach_fwd``, ``sreach_point``,
``env.step`` and ``ShieldWrapper.step`` (issue 12).

For every entry point of ``tests/strategies.py``'s registry: whatever the input (badly scaled,
complex, ragged, empty, NaN/inf, wrong types), the call returns a result with finite
numbers and probabilities in [0, 1], or raises TypeError/ValueError naming the argument.
About 100 examples per entry point, no deadline; ``benchmarks/fuzz_long.py`` runs the same
registry with >= 10^4 examples each.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings

from strategies import ENTRY_POINTS, run_call

FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])


@pytest.mark.parametrize("ep", ENTRY_POINTS, ids=lambda ep: ep.name)
def test_fuzz_entry_point(ep):
    outcomes = {"accepted": 0, "rejected": 0}

    @FUZZ
    @given(ep.calls)
    def prop(call):
        outcomes[run_call(call, ep.check)] += 1

    prop()
    # the strategies must exercise both sides of the contract
    assert outcomes["accepted"] > 0 and outcomes["rejected"] > 0, outcomes
