"""report.figures.encode: a PNG laid out once and drawn once is matplotlib's own savefig, byte
for byte (savefig draws a figure with a layout engine twice, the first time only to lay it out).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import pytest

from camplat_ident.report import figures as fig
from camplat_ident.report import outputs
from camplat_ident.results import AnalysisResult

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_4c.mcap"


@pytest.fixture(scope="module")
def sample_result(sample_analysis: AnalysisResult) -> AnalysisResult:
    return sample_analysis  # analyze_logs([SAMPLE]) (jobs=1), shared per session (conftest)


@pytest.mark.slow
@pytest.mark.parametrize("dpi", [110, 37])
def test_encoded_pngs_are_savefigs_bytes(sample_result: AnalysisResult, dpi: int) -> None:
    """Each of the sample log's figures (all six, with constrained layout), at the default
    and at an odd resolution: encode's bytes are those of matplotlib's savefig; the figure
    keeps its layout engine, so an SVG after the PNG is the SVG savefig makes."""
    makers = outputs._makers(sample_result.segments, sample_result.validation_windows, False)
    assert len(makers) == 6
    for stem, make in makers.items():
        ours, theirs = make(), make()
        engine = ours.get_layout_engine()
        assert engine is not None, stem
        assert fig.encode(ours, "png", dpi) == fig._saved(theirs, "png", dpi), stem
        assert ours.get_layout_engine() is engine and ours.get_dpi() == theirs.get_dpi()
        assert fig.encode(ours, "svg") == fig._saved(theirs, "svg", fig.DEFAULT_DPI), stem
        fig.close(ours)
        fig.close(theirs)


def test_a_matplotlibrc_with_constrained_layout_on_changes_nothing() -> None:
    """With the user's rc asking for constrained layout on every figure, encode still draws
    the figure once, as laid out, and its bytes are savefig's."""
    plt = fig._pyplot()
    with matplotlib.rc_context({"figure.constrained_layout.use": True}):
        made = []
        for _ in range(2):
            figure, axes = plt.subplots(2, 2, figsize=(4, 3), layout="constrained")
            for i, ax in enumerate(axes.flat):
                ax.plot([0, 1, 2], [0, i, 1])
                ax.set_ylabel(f"long label {i} [N m]")
            figure.suptitle("τ over time")
            made.append(figure)
        assert fig.encode(made[0], "png", 60) == fig._saved(made[1], "png", 60)
        assert made[0].get_layout_engine() is not None
    for figure in made:
        fig.close(figure)


def _small(plt: object) -> object:
    figure, ax = plt.subplots(figsize=(3, 2), layout="constrained")  # type: ignore[attr-defined]
    ax.plot([0, 1], [1, 0])
    ax.set_ylabel("J [kg m²]")
    return figure


def test_a_laid_out_png_is_drawn_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """savefig draws a constrained figure twice; encode once (the saving), with the same
    bytes; a figure without axes and an SVG go to savefig as they are."""
    from matplotlib.figure import Figure

    plt = fig._pyplot()
    draws: list[int] = []
    real = Figure.draw

    def counted(self: Figure, renderer: object) -> None:
        draws.append(1)
        real(self, renderer)

    monkeypatch.setattr(Figure, "draw", counted)
    ours, theirs = _small(plt), _small(plt)
    assert fig.encode(ours, "png", 50) == fig._saved(theirs, "png", 50)  # type: ignore[arg-type]
    assert len(draws) == 3  # once here, twice in savefig
    empty = plt.figure(layout="constrained")
    draws.clear()
    fig.encode(empty, "png", 30)
    assert len(draws) == 2  # savefig's own way (Figure.draw lays out no axes-less figure)
    for figure in (ours, theirs, empty):
        fig.close(figure)


def test_the_layout_engine_and_dpi_are_restored_when_saving_fails(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    plt = fig._pyplot()
    figure = _small(plt)
    engine, dpi = figure.get_layout_engine(), figure.get_dpi()  # type: ignore[attr-defined]

    def broken(*_: object) -> bytes:
        raise OSError("disk full")

    monkeypatch.setattr(fig, "_saved", broken)
    with pytest.raises(OSError, match="disk full"):
        fig.encode(figure, "png", 77)
    assert figure.get_layout_engine() is engine  # type: ignore[attr-defined]
    assert figure.get_dpi() == dpi  # type: ignore[attr-defined]
    fig.close(figure)
