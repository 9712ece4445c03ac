"""Plotly figures (as plain JSON dicts) of a dataset's manifest and views: the paper's pictures."""

from __future__ import annotations

import numpy as np

from schemas.manifest import DatasetViews, GridEntropy, Manifest

MAX_CURVE_DEMOS = 60  # distance curves drawn per dataset (views.json keeps up to 500)


def _layout(title: str, **kw) -> dict:
    # The title sits below the row of Plotly's toolbar (top right, about 30 px high), so a long
    # title never runs under it; the width comes from the page (the plots are responsive).
    return {
        "title": {
            "text": title,
            "font": {"size": 14},
            "x": 0.01,
            "xanchor": "left",
            "yref": "container",
            "y": 1,
            "yanchor": "top",
            "pad": {"t": 34},
        },
        "margin": {"l": 55, "r": 20, "t": 72, "b": 45},
        "height": 420,
        "autosize": True,
        **kw,
    }


def entropy_heatmap(report: GridEntropy, title: str) -> dict:
    """Cell entropies over the xy grid (white where there is no data), x to the right, y up."""
    grid = report.grid
    nx, ny = len(grid), len(grid[0]) if grid else 0
    ox, oy = report.origin
    c = report.cell_size
    z = [[grid[i][j] for i in range(nx)] for j in range(ny)]  # rows = y, as Plotly draws them
    return {
        "data": [
            {
                "type": "heatmap",
                "z": z,
                "x": [round(ox + (i + 0.5) * c, 4) for i in range(nx)],
                "y": [round(oy + (j + 0.5) * c, 4) for j in range(ny)],
                "zmin": 0,
                "zmax": 1,
                "colorscale": "Viridis",
                "colorbar": {"title": {"text": "H"}},
                "hoverongaps": False,
            }
        ],
        "layout": _layout(
            f"{title} (mean {report.mean:.3f})" if report.mean is not None else title,
            xaxis={"title": {"text": "x (m)"}, "constrain": "domain"},
            yaxis={"title": {"text": "y (m)"}, "scaleanchor": "x"},
        ),
    }


def distance_curves(manifest: Manifest, views: DatasetViews) -> dict:
    """Normalised distance to goal against completion per demo, regrasps as dots, regrasp entropy as bars."""
    data = []
    reg = manifest.entropy.regrasp
    n = len(reg.entropy)
    data.append(
        {
            "type": "bar",
            "x": [(i + 0.5) / n for i in range(n)],
            "y": reg.entropy,
            "width": 1.0 / n,
            "marker": {"color": "rgba(128,128,128,0.35)"},
            "name": "regrasp entropy",
            "yaxis": "y2",
            "hovertemplate": "interval %{x:.2f}: H=%{y:.2f}<extra></extra>",
        }
    )
    for d in views.curves[:MAX_CURVE_DEMOS]:
        data.append(
            {
                "type": "scatter",
                "mode": "lines",
                "x": d.completion,
                "y": d.distance,
                "line": {"width": 1},
                "name": f"demo {d.attempt}",
                "showlegend": False,
                "opacity": 0.7,
            }
        )
        if d.regrasps:
            data.append(
                {
                    "type": "scatter",
                    "mode": "markers",
                    "x": d.regrasps,
                    "y": list(np.interp(d.regrasps, d.completion, d.distance)),
                    "marker": {"size": 4},
                    "showlegend": False,
                    "hoverinfo": "skip",
                }
            )
    return {
        "data": data,
        "layout": _layout(
            f"distance to goal (regrasp entropy mean {reg.mean:.3f})",
            xaxis={"title": {"text": "completion"}, "range": [0, 1]},
            yaxis={"title": {"text": "D / D(start)"}, "rangemode": "tozero"},
            yaxis2={"overlaying": "y", "side": "right", "range": [0, 1], "title": {"text": "regrasp H"}},
            showlegend=False,
        ),
    }


def progress_histogram(manifest: Manifest) -> dict:
    p = manifest.entropy.progress
    e = p.bin_edges
    centers = [(a + b) / 2 for a, b in zip(e[:-1], e[1:])]
    colors = ["#d62728" if c < 0 else "#1f77b4" for c in centers]
    title = "progress per contact segment"
    if p.entropy is not None and p.negative_fraction is not None:
        title += f" (H {p.entropy:.3f}, {p.negative_fraction:.1%} negative)"
    return {
        "data": [{"type": "bar", "x": centers, "y": p.counts, "width": e[1] - e[0], "marker": {"color": colors}}],
        "layout": _layout(
            title, xaxis={"title": {"text": "D(start) − D(end)"}}, yaxis={"title": {"text": "segments"}}, bargap=0
        ),
    }


def example_paths(manifest: Manifest, views: DatasetViews) -> dict:
    """Top view of example demos: executed (solid) against planned (dashed) object paths, the goal as a star."""
    data = []
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    for k, ex in enumerate(views.examples):
        col = palette[k % len(palette)]
        for key, path, dash in (("executed", ex.executed, "solid"), ("planned", ex.planned, "dash")):
            pts = np.asarray(path)
            data.append(
                {
                    "type": "scatter",
                    "mode": "lines",
                    "x": pts[:, 0].tolist(),
                    "y": pts[:, 1].tolist(),
                    "line": {"color": col, "dash": dash, "width": 1.5},
                    "name": f"demo {ex.demo} {key}",
                }
            )
        data.append(
            {
                "type": "scatter",
                "mode": "markers",
                "x": [ex.executed[0][0]],
                "y": [ex.executed[0][1]],
                "marker": {"color": col, "size": 8, "symbol": "circle-open"},
                "showlegend": False,
            }
        )
    g = manifest.goal
    if g:
        data.append(
            {
                "type": "scatter",
                "mode": "markers",
                "x": [g[0]],
                "y": [g[1]],
                "name": "goal",
                "marker": {"symbol": "star", "size": 14, "color": "black"},
            }
        )
    return {
        "data": data,
        "layout": _layout(
            "example demos, top view (solid executed, dashed planned)",
            xaxis={"title": {"text": "x (m)"}},
            yaxis={"title": {"text": "y (m)"}, "scaleanchor": "x"},
            height=380,
        ),
    }


def dataset_figures(manifest: Manifest, views: DatasetViews) -> dict[str, dict]:
    ent = manifest.entropy
    return {
        "velocity_linear": entropy_heatmap(ent.velocity_linear, "linear velocity-direction entropy"),
        "velocity_angular": entropy_heatmap(ent.velocity_angular, "angular velocity-direction entropy"),
        "distance": distance_curves(manifest, views),
        "progress": progress_histogram(manifest),
        "examples": example_paths(manifest, views),
    }
