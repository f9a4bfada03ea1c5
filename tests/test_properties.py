"""Property-based tests (hypothesis): selector parser, time alignment, estimator step."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from camplat_ident import AxisConstants, EstimatorOptions, replay
from camplat_ident.analysis.align import message_slots, to_grid
from camplat_ident.io.selectors import Selector, SelectorError, Step, parse_selector

identifier = st.from_regex(r"[a-z_][a-z0-9_]{0,8}", fullmatch=True)
topic = st.lists(identifier, min_size=1, max_size=3).map(lambda parts: "/" + "/".join(parts))
index = st.one_of(st.integers(0, 99), identifier.filter(lambda s: not s.isdigit()))
step = st.builds(Step, identifier, st.lists(index, max_size=2).map(tuple))
selector = st.builds(Selector, topic, st.lists(step, min_size=1, max_size=3).map(tuple))


@given(selector)
def test_selector_round_trip(sel: Selector) -> None:
    assert parse_selector(str(sel)) == sel


@given(st.text(max_size=40))
def test_selector_parser_raises_only_selector_errors(text: str) -> None:
    try:
        sel = parse_selector(text)
    except SelectorError as err:
        message = str(err)
        sel = None
    if sel is None:
        assert "e.g." in message  # every refusal shows an example
    else:
        assert sel.topic and sel.path


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(30, 400),
    jitter=st.floats(0.0, 0.3),
    drop=st.floats(0.0, 0.3),
    seed=st.integers(0, 2**16),
)
def test_alignment_is_a_uniform_grid_that_keeps_values(
    n: int, jitter: float, drop: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    T = 1e-3
    t = np.arange(n) * T + rng.uniform(0, jitter * T, n)
    keep = rng.uniform(size=n) >= drop
    keep[[0, -1]] = True
    angle = np.cumsum(rng.normal(size=n))
    current = rng.normal(size=n)
    tk = t[keep]
    # one message per sample (else the angle is interpolated, see to_grid): a rare draw
    # loses half of them
    assume(abs(np.median(np.diff(tk)) / T - 1.0) < 0.2)
    ref = (tk, angle[keep] + 1.0)  # a reference on the angle's topic, held over lost messages
    g = to_grid(tk[0], tk[-1], T, (tk, angle[keep]), (tk, current[keep]), ref)  # one time array
    apart = to_grid(
        tk[0], tk[-1], T, (tk, angle[keep]), (tk.copy(), current[keep]), (tk.copy(), ref[1])
    )
    np.testing.assert_array_equal(g.current, apart.current)
    np.testing.assert_array_equal(g.reference, apart.reference)
    assert g.reference is not None and np.isfinite(g.reference).all()
    assert np.allclose(np.diff(g.time_s), T)
    assert g.time_s.size == int(np.floor((t[keep][-1] - t[keep][0]) / T + 1e-9)) + 1
    finite = np.isfinite(g.angle)
    assert g.n_dropped == int((~finite).sum())
    assert np.all(np.isin(g.angle[finite], angle[keep]))  # snapped, not invented
    assert np.all(np.isnan(g.current[~finite]))
    assert np.all(np.isfinite(g.current[finite]))
    # fields of one message stay together: each slot's current is its angle's message's
    pairs = dict(zip(angle[keep].tolist(), current[keep].tolist(), strict=True))
    assert [pairs[a] for a in g.angle[finite].tolist()] == g.current[finite].tolist()


@settings(max_examples=80, deadline=None)
@given(
    n=st.integers(1, 300),
    jitter=st.floats(0.0, 1.2),
    drop=st.floats(0.0, 0.3),
    seed=st.integers(0, 2**16),
)
def test_message_slots_shortcut_equals_the_running_median(
    n: int, jitter: float, drop: float, seed: int
) -> None:
    """The shortcut for monotone rounded offsets gives exactly the full running median."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    T = 1e-3
    t = np.arange(n) * T + rng.normal(0, jitter * T, n)
    t = np.sort(t[rng.uniform(size=n) >= drop]) if n > 1 else t
    if t.size == 0:
        return
    k = np.arange(t.size)
    offset = (t - t[0]) / T - k
    window = max(min(31, t.size if t.size % 2 else t.size - 1), 1)
    median = ndimage.median_filter(offset, size=window, mode="nearest")
    expected = k + np.round(median - median[0])
    np.testing.assert_array_equal(message_slots(t, float(t[0]), T), expected)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    angle_scale=st.floats(1e-6, 1e3),
    current_scale=st.floats(1e-6, 1e3),
    n=st.integers(50, 3000),
)
def test_estimator_step_finite_in_finite_out(
    seed: int, angle_scale: float, current_scale: float, n: int
) -> None:
    rng = np.random.default_rng(seed)
    angle = np.cumsum(rng.normal(size=n)) * angle_scale * 1e-3
    current = rng.normal(size=n) * current_scale
    result = replay(angle, current, AxisConstants(0.1, 1e-3), EstimatorOptions())
    estimates = result.outputs[:, 5:11]  # J, d, tau_c, tau_u, trace P, error
    assert np.all(np.isfinite(estimates[:, :5]))
    P = result.covariance
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0
