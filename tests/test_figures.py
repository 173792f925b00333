"""fig5.png drawn by the figure process (workbench.figures.FigureProcess) is the figure drawn
in-process, and a failed process leaves the drawing to the caller."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def result():
    from workbench.viewer.synthetic import synthetic_result

    return synthetic_result(duration=4.0, rate=50.0, fps=15.0)


def test_the_figure_process_draws_the_in_process_figure(result, tmp_path):
    from workbench.figures import FigureProcess, fig5

    fig5(result, tmp_path / "here.png")
    figures = FigureProcess()
    assert figures._proc is not None
    figures.start(result, tmp_path / "there.png")
    figures.wait()
    figures.close()
    assert (tmp_path / "there.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_a_dead_figure_process_leaves_the_figure_to_the_caller(result, tmp_path):
    from workbench.figures import FigureProcess, fig5

    fig5(result, tmp_path / "here.png")
    figures = FigureProcess()
    figures._proc.kill()
    figures._proc.join(5)
    figures.start(result, tmp_path / "there.png")
    figures.wait()
    figures.close()
    assert (tmp_path / "there.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_an_error_in_the_figure_process_is_raised_here_as_itself(result, tmp_path):
    from workbench.figures import FigureProcess

    figures = FigureProcess()
    figures.start(result, tmp_path / "no-such-folder" / "fig5.png")
    with pytest.raises(FileNotFoundError):
        figures.wait()
    figures.close()
