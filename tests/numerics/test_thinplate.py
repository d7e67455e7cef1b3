"""The thin-plate residual map: the interpolating and the smoothing spline, its patches, the
combined fit."""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.interpolate import RBFInterpolator

from app.numerics.errors import EstimationError, ParameterError
from app.numerics.lattice import Lattice, NodeData
from app.numerics.methods import fit_model
from app.numerics.models import combined, thinplate
from app.numerics.models.thinplate import tps_table
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.serialize import dump_model, load_model
from app.numerics.simulate import SimulatedDevice, simulate_plate

from .conftest import points_on_plate

PLATE = Plate(9, 13, 3.0, 3.0)
LATTICE = Lattice.of_plate(PLATE)
NODES = LATTICE.nodes().reshape(-1, 2)


def _field(p: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(p[:, 0] / 7) * np.cos(p[:, 1] / 5), 1e-3 * p[:, 0] * p[:, 1]], -1)


def _table_at(table, pts: np.ndarray) -> np.ndarray:
    out = np.zeros_like(pts)
    table.add_to(LATTICE, pts, out)
    return out


def test_the_patches_are_scipys_thin_plate_spline() -> None:
    """Exact at the nodes; between them the Hermite patches of the spline's values,
    slopes and cross derivatives are within 0.4 % of the field's size of scipy's
    thin-plate RBF through the same values (an independent solve and evaluation)."""
    values = _field(NODES)
    table = tps_table(LATTICE, NODES, values)
    assert_allclose(_table_at(table, NODES), values, rtol=0, atol=1e-12)
    pts = points_on_plate(PLATE, 5000, seed=1)
    reference = RBFInterpolator(NODES, values, kernel="thin_plate_spline")(pts)
    assert np.abs(_table_at(table, pts) - reference).max() < 4e-3 * np.abs(values).max()
    assert table.smoothing == {"interpolant": "thin-plate spline", "nodes": NODES.shape[0]}


def test_the_slopes_at_the_nodes_are_the_splines() -> None:
    """The patches carry the spline's gradient at each node (central differences of
    scipy's spline there), so the table is C¹ across the cells."""
    values = _field(NODES)
    table = tps_table(LATTICE, NODES, values)
    rbf = RBFInterpolator(NODES, values, kernel="thin_plate_spline")
    inner = NODES[(np.abs(NODES[:, 0]) < 15) & (np.abs(NODES[:, 1]) < 9)]
    h = 1e-5
    for d in (np.array([h, 0.0]), np.array([0.0, h])):
        ours = (_table_at(table, inner + d) - _table_at(table, inner - d)) / (2 * h)
        theirs = (rbf(inner + d) - rbf(inner - d)) / (2 * h)
        assert_allclose(ours, theirs, rtol=0, atol=1e-6)


def test_scattered_sites_and_holes() -> None:
    """Sites off the lattice (a forward map's base images) are met to the patches'
    accuracy; nodes without a site are filled by the spline."""
    rng = np.random.default_rng(2)
    keep = rng.random(NODES.shape[0]) > 0.1
    sites = NODES[keep] + rng.normal(0.0, 0.01, (keep.sum(), 2))
    values = _field(sites)
    table = tps_table(LATTICE, sites, values)
    # sites 0.01 mm off the nodes: the patches meet them to O(δ²) of the spline's
    # second derivative (the spline's own log singularity at the site)
    assert_allclose(_table_at(table, sites), values, rtol=0, atol=3e-5)
    reference = RBFInterpolator(sites, values, kernel="thin_plate_spline")(NODES[~keep])
    assert_allclose(_table_at(table, NODES[~keep]), reference, rtol=0, atol=1e-9)


def test_degenerate_and_oversized_plates_are_refused(monkeypatch) -> None:
    line = np.stack([np.linspace(-10, 10, 8), np.zeros(8)], -1)
    near = line + [0.0, 1e-14] * np.random.default_rng(1).normal(size=line.shape)
    for sites, smooth in ((line, False), (line, True), (near, True)):
        with pytest.raises(EstimationError) as err:
            tps_table(LATTICE, sites, np.ones((8, 2)), smooth=smooth)
        assert err.value.message == (
            "the thin-plate residual map cannot be solved on these 8 nodes (all on one "
            "line, or two at the same place)"
        )
    monkeypatch.setattr(thinplate, "MAX_NODES", 100)
    with pytest.raises(EstimationError) as err:
        tps_table(LATTICE, NODES, _field(NODES))
    assert err.value.message == (
        "a thin-plate residual map takes at most 100 nodes (its dense solve grows as n³), "
        "the plate has 117: use residual_interpolant 'spline'"
    )


def test_residual_step_must_be_one() -> None:
    with pytest.raises(ParameterError) as err:
        FitParams(method="combined", residual_interpolant="tps", residual_step=2)
    assert err.value.field == "residual_step"
    assert err.value.message == (
        "residual_step must be 1 with residual_interpolant 'tps' (the thin-plate spline "
        "passes through every node), got 2"
    )
    with pytest.raises(ParameterError) as err:
        FitParams(method="combined", residual_interpolant="thin-plate")
    assert err.value.field == "residual_interpolant"


@pytest.mark.parametrize("base", ["poly", "radial"])
def test_the_combined_fit_passes_through_every_node_and_exports(base: str) -> None:
    plate = Plate(9, 9, 20.0, 20.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), repetitions=1, seed=4)
    data = NodeData.of_measurement(sim.measurement)
    params = FitParams(method="combined", combined_base=base, residual_interpolant="tps")
    model = fit_model(data, params)
    assert model.interpolant == "tps" and model.forward_on_base
    U, X, *_ = data.flat()
    # the forward map is read at the base images, a few µm off the nodes: met to 1e-8 mm
    assert_allclose(model.forward(U).points, X, rtol=0, atol=1e-8)
    assert_allclose(model.inverse(X).points, U, rtol=0, atol=1e-9 * 1e3)  # counts
    again = load_model(dump_model(model))
    assert again.interpolant == "tps"
    xy = points_on_plate(plate, 2000, seed=5)
    assert_allclose(again.inverse(xy).points, model.inverse(xy).points, rtol=0, atol=0)
    exact = FitParams(
        method="combined", combined_base=base, residual_interpolant="tps", inverse="exact"
    )
    uv = fit_model(data, exact).inverse(xy)
    assert_allclose(model.forward(uv.points).points, xy, rtol=0, atol=1e-9)


def test_the_closed_form_leave_out_is_the_spline_through_the_other_folds() -> None:
    """(B_FF)⁻¹ (B y)_F for every fold at once equals scipy's spline fitted without the
    fold and evaluated there."""
    rng = np.random.default_rng(3)
    sites = NODES + rng.normal(0.0, 0.05, NODES.shape)
    values = _field(sites) + rng.normal(0.0, 0.01, sites.shape)
    folds = rng.permutation(NODES.shape[0]) % 7
    got = thinplate.held_out(LATTICE, sites, values, folds)
    for f in range(7):
        out = folds == f
        spline = RBFInterpolator(sites[~out], values[~out], kernel="thin_plate_spline")
        assert_allclose(got[out], values[out] - spline(sites[out]), rtol=0, atol=1e-8)


def test_large_plates_hold_the_base_and_agree_with_refits(monkeypatch) -> None:
    """Above 300 nodes the folds keep the base fitted once: within 0.5 % of refitting
    base and spline per fold (357 nodes: 2.6425 against 2.6456 µm), ~10× faster."""
    from app.numerics import crossval

    plate = Plate(17, 21, 8.0, 8.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), repetitions=1, seed=3)
    data = NodeData.of_measurement(sim.measurement)
    params = FitParams(method="combined", residual_interpolant="tps")
    closed = crossval.cross_validate(data, params)
    assert closed.method == "closed form"
    monkeypatch.setattr(crossval, "THIN_PLATE_REFIT_NODES", 10_000)
    refit = crossval.cross_validate(data, params)
    assert refit.method == "refit"
    for a, b in ((closed.forward, refit.forward), (closed.inverse, refit.inverse)):
        ratio = np.sqrt(np.mean(np.sum(a**2, 1)) / np.mean(np.sum(b**2, 1)))
        assert abs(ratio - 1.0) < 5e-3


def test_auto_takes_thin_plate_maps_on_coarser_plates_only() -> None:
    from app.numerics.selection import selection_table

    plate = Plate(27, 27, 5.0, 5.0)  # 729 nodes
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), repetitions=1, seed=1)
    candidates = [
        {"method": "poly", "degree": 3},
        {"method": "combined", "residual_interpolant": "tps"},
    ]
    rows = selection_table(sim.measurement, FitParams(), candidates)["candidates"]
    assert rows[1]["error"] is None  # asked for: evaluated
    rows = selection_table(sim.measurement, FitParams(method="auto"))["candidates"]
    skipped = [r for r in rows if r["params"].get("residual_interpolant") == "tps"]
    assert len(skipped) == 2
    assert all(
        r["error"] == "not evaluated: auto takes a thin-plate map on plates of at most 700 "
        "nodes (its dense solves), this one has 729; ask for it among the candidates of "
        "POST /selection"
        for r in skipped
    )
    smoothing = [r for r in rows if r["params"].get("residual_interpolant") == "tps-smooth"]
    assert [r["label"] for r in smoothing] == [
        "combined degree 1 + smoothing thin-plate",
        "combined degree 3 + smoothing thin-plate",
        "combined radial 3+t + smoothing thin-plate",
    ]
    assert all(
        r["error"] == "not evaluated: auto takes a smoothing thin-plate map on plates of at "
        "most 300 nodes (its dense solves), this one has 729; ask for it among the "
        "candidates of POST /selection"
        for r in smoothing
    )


def test_a_smoothing_maps_folds_are_refitted() -> None:
    """Its λ chosen on the whole plate knows the held-out nodes: every fold chooses its
    own, whatever the plate's size."""
    from app.numerics import crossval

    plate = Plate(17, 21, 8.0, 8.0)  # 357 nodes, above the interpolating map's limit
    sim = simulate_plate(plate, SimulatedDevice.measuring_table(plate), repetitions=1, seed=3)
    data = NodeData.of_measurement(sim.measurement)
    cv = crossval.cross_validate(
        data, FitParams(method="combined", residual_interpolant="tps-smooth")
    )
    assert cv.method == "refit"


# ------------------------------------------------------------ the smoothing thin-plate spline


def _hat(sites: np.ndarray, lam: float) -> np.ndarray:
    """The smoother matrix A (ŷ = A y) of the smoothing spline, by dense solves of the
    system for every unit vector: the brute force that the eigenvalue sums must equal."""
    k = sites.shape[0]
    system = thinplate._system(sites)
    system[np.arange(k), np.arange(k)] += lam  # [[Φ + λI, P], [Pᵀ, 0]]
    rhs = np.zeros((k + 3, k))
    rhs[:k] = np.eye(k)
    sol = np.linalg.solve(system, rhs)
    return thinplate._phi(sites, sites) @ sol[:k] + np.column_stack([np.ones(k), sites]) @ sol[k:]


def _noisy(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centre, scale = thinplate._frame(LATTICE)
    sites = (NODES - centre) / scale
    return sites, _field(NODES) + rng.normal(0.0, 0.2, NODES.shape)


@pytest.mark.parametrize("noise", [None, np.array([0.04, 0.04])])
def test_the_smoothing_is_the_brute_force_minimum_of_its_rule(noise) -> None:
    """GCV (noise unknown) or the unbiased risk estimate (noise known), computed from the
    explicit smoother matrix at every λ tried: the λ chosen is its minimum, and the score
    and effective degrees of freedom recorded are its values there."""
    sites, values = _noisy(6)
    chosen = thinplate.choose_smoothing(sites, values, noise)
    k = sites.shape[0]
    rel = thinplate.RELATIVE_LAMBDAS
    q = np.linalg.qr(np.column_stack([np.ones(k), sites]), mode="complete")[0][:, 3:]
    top = np.linalg.eigvalsh(q.T @ thinplate._phi(sites, sites) @ q).max()
    for o, name in enumerate(("x", "y")):
        scores, edfs = [], []
        for lam in rel * top:
            A = _hat(sites, lam)
            rss = float(np.sum((values[:, o] - A @ values[:, o]) ** 2))
            edf = float(np.trace(A))
            if noise is None:
                scores.append(k * rss / (k - edf) ** 2)
            else:
                scores.append(rss / k - noise[o] + 2 * noise[o] * edf / k)
            edfs.append(edf)
        i = int(np.argmin(scores))
        got = chosen[name]
        assert got["rule"] == ("gcv" if noise is None else "risk")
        assert_allclose(got["lambda"], rel[i] * top, rtol=1e-12)
        assert_allclose(got[got["rule"]], scores[i], rtol=1e-6)
        assert_allclose(got["edf"], edfs[i], rtol=1e-6)
        assert 3.0 < got["edf"] < k - 1.0  # neither the affine part nor interpolation


def test_the_smoothing_table_is_scipys_smoothing_spline() -> None:
    """At the nodes the table holds scipy's thin-plate RBF with ``smoothing`` the λ it
    records (in the plate's centred, scaled frame): an independent solve."""
    sites, values = _noisy(7)
    table = tps_table(LATTICE, NODES, values, smooth=True)
    info = table.smoothing
    assert info["interpolant"] == "thin-plate smoothing spline"
    assert info["nodes"] == NODES.shape[0]
    for o, name in enumerate(("x", "y")):
        rbf = RBFInterpolator(
            sites, values[:, o], kernel="thin_plate_spline", smoothing=info[name]["lambda"]
        )
        assert_allclose(_table_at(table, NODES)[:, o], rbf(sites), rtol=0, atol=1e-10)
    # and it smooths: the noise (0.2) is mostly gone, the field (size 1) stays
    assert np.sqrt(np.mean((_table_at(table, NODES) - _field(NODES)) ** 2)) < 0.1


@pytest.mark.parametrize("repetitions", [1, 4])
def test_the_combined_fit_with_a_smoothing_thin_plate_map(repetitions: int) -> None:
    """A smooth distortion read with 1 µm noise: the smoothing map's true error well
    below the interpolating map's (which carries every node's noise), its λ by GCV (or
    the spectrum's noise) read once and by the risk estimate with the repetitions' noise;
    exported and read back
    bit for bit; its exact inverse inverts its forward map."""
    plate = Plate(13, 13, 10.0, 10.0)
    device = SimulatedDevice.measuring_table(plate)  # 0.85 / 0.36 µm read once, 0.43 / 0.23
    sim = simulate_plate(plate, device, repetitions=repetitions, noise_um=1.0, seed=9)
    data = NodeData.of_measurement(sim.measurement)
    xy = points_on_plate(plate, 4000, seed=10)
    uv = device.distort(xy)
    errors = {}
    for interpolant in ("tps", "tps-smooth"):
        model = fit_model(data, FitParams(method="combined", residual_interpolant=interpolant))
        assert model.interpolant == interpolant
        errors[interpolant] = np.sqrt(np.mean((model.forward(uv).points - xy) ** 2)) * 1e3
    assert errors["tps-smooth"] < 0.6 * errors["tps"]
    for table in (model.forward_table, model.inverse_table):
        for name in ("x", "y"):
            info = table.smoothing[name]
            if repetitions > 1:
                assert (info["rule"], info["noise_from"]) == ("risk", "repetitions")
            else:  # GCV, or the risk estimate with the noise the spectrum shows
                assert info["rule"] == "gcv" or info["noise_from"] == "spectrum"
    again = load_model(dump_model(model))
    assert again.interpolant == "tps-smooth"
    assert_allclose(again.forward(uv).points, model.forward(uv).points, rtol=0, atol=0)
    exact = fit_model(
        data, FitParams(method="combined", residual_interpolant="tps-smooth", inverse="exact")
    )
    assert_allclose(exact.forward(exact.inverse(xy).points).points, xy, rtol=0, atol=1e-9)


def test_a_smoothing_map_takes_every_node() -> None:
    with pytest.raises(ParameterError) as err:
        FitParams(method="combined", residual_interpolant="tps-smooth", residual_step=3)
    assert err.value.field == "residual_step"
    assert err.value.message == (
        "residual_step must be 1 with residual_interpolant 'tps-smooth' (the spline takes "
        "every node and chooses its own smoothing), got 3"
    )


def test_a_spectrum_showing_less_noise_than_gcv_implies_decides() -> None:
    """Read once, GCV's λ implies a noise RSS / tr(I − A); a lower figure read off the
    residuals' spectrum replaces it (the risk estimate with that noise, less smoothing),
    a higher one leaves GCV's choice."""
    sites, values = _noisy(11)
    gcv = thinplate.choose_smoothing(sites, values)
    low = thinplate.choose_smoothing(sites, values, spectral_var=(0.01, 1.0))
    assert low["x"]["rule"] == "risk" and low["x"]["noise_from"] == "spectrum"
    assert low["x"]["noise_var"] == 0.01
    assert low["x"]["lambda"] < gcv["x"]["lambda"]
    risk = thinplate.choose_smoothing(sites, values, np.array([0.01, 0.01]))
    assert low["x"]["lambda"] == risk["x"]["lambda"]
    assert risk["x"]["noise_from"] == "repetitions"
    assert low["y"] == gcv["y"]  # 1.0 is above the 0.04 GCV implies


def test_a_film_scanner_read_once_keeps_its_ripples(monkeypatch) -> None:
    """Ripples 2.5 steps long read once on 24 × 24 nodes: the spectrum's noise keeps
    them where GCV alone smoothed them away (1.84 µm true error; 1.33 with it)."""
    plate = Plate(24, 24, 8.0, 8.0)
    device = SimulatedDevice.film_scanner(plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=26)
    data = NodeData.of_measurement(sim.measurement)
    params = FitParams(method="combined", degree=3, residual_interpolant="tps-smooth")
    xy = points_on_plate(plate, 4000, seed=12)
    uv = device.distort(xy)

    def error(model) -> float:
        return float(np.sqrt(np.mean(np.sum((model.forward(uv).points - xy) ** 2, 1)))) * 1e3

    model = fit_model(data, params)
    assert model.forward_table.smoothing["x"]["noise_from"] == "spectrum"
    with_spectrum = error(model)
    monkeypatch.setattr(combined, "_spectral_noise", lambda residuals, valid: (None, None))
    gcv_alone = fit_model(data, params)
    assert gcv_alone.forward_table.smoothing["x"]["rule"] == "gcv"
    assert with_spectrum < 1.4 < 1.8 < error(gcv_alone)


def test_the_noise_a_smoothing_map_keeps_is_its_smoother_squared() -> None:
    """diag(A Aᵀ) of the explicit smoother less the affine projection's leverage (what a
    base under the spline fitted already); the whole noise beyond it when interpolating."""
    sites, _ = _noisy(12)
    k = sites.shape[0]
    P = np.column_stack([np.ones(k), sites])
    affine = np.sum(np.linalg.qr(P)[0] ** 2, axis=1)
    for lam in (1e-4, 1e-2, 1.0):
        A = _hat(sites, lam)
        got = thinplate.kept_noise(LATTICE, NODES, lam)
        assert_allclose(got, np.sum(A * A, axis=1) - affine, rtol=0, atol=1e-8)
    assert_allclose(thinplate.kept_noise(LATTICE, NODES, 0.0), 1.0 - affine, atol=1e-12)


def test_a_smoothing_map_that_kept_every_degree_of_freedom_passes_every_node() -> None:
    _, values = _noisy(13)
    assert thinplate.passes_every_node(tps_table(LATTICE, NODES, values))
    smooth = tps_table(LATTICE, NODES, values, smooth=True)
    assert not thinplate.passes_every_node(smooth)
    # noise-free: GCV takes the smallest λ, every degree of freedom kept
    exact = tps_table(LATTICE, NODES, _field(NODES), smooth=True)
    assert [exact.smoothing[o]["edf"] for o in ("x", "y")] == pytest.approx([117.0, 117.0])
    assert thinplate.passes_every_node(exact)
    # white noise alone: smoothed to its affine part (3 degrees of freedom)
    noise = np.random.default_rng(1).normal(size=NODES.shape)
    flat = tps_table(LATTICE, NODES, noise, smooth=True)
    assert [flat.smoothing[o]["edf"] for o in ("x", "y")] == pytest.approx([3.0, 3.0], abs=0.1)
    assert not thinplate.passes_every_node(flat)


def test_a_smoothing_map_on_too_large_a_plate_is_refused(monkeypatch) -> None:
    monkeypatch.setattr(thinplate, "MAX_SMOOTH_NODES", 100)
    _, values = _noisy(14)
    tps_table(LATTICE, NODES, values)  # the interpolating map takes 117
    with pytest.raises(EstimationError) as err:
        tps_table(LATTICE, NODES, values, smooth=True)
    assert err.value.message == (
        "a smoothing thin-plate residual map takes at most 100 nodes (its smoothing is "
        "chosen by an eigendecomposition, in every fold of its cross-validation too, which "
        "grows as n³), the plate has 117: use residual_interpolant 'spline'"
    )
