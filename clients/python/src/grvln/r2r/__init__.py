"""The R2R world on the client side: episode files, connectivity graphs, the feature TSV, a
small simulator with vln-client's candidate geometry, and the R2R metrics.
"""

from .episodes import R2rEpisode, check_paths, load_r2r, parse_r2r, scans_of
from .features import FeatureTsv, tsv_line
from .graph import Connectivity, ScanGraph, Viewpoint, heading_elevation, normalize_angle
from .metrics import METRICS, EpisodeScore, Summary, dtw, ndtw, score_episode, score_trajectories
from .sim import NavigableLocation, Observation, Walker, closest_view, navigable, view_elevation, view_heading

__all__ = [
    "METRICS",
    "Connectivity",
    "EpisodeScore",
    "FeatureTsv",
    "NavigableLocation",
    "Observation",
    "R2rEpisode",
    "ScanGraph",
    "Summary",
    "Viewpoint",
    "Walker",
    "check_paths",
    "closest_view",
    "dtw",
    "heading_elevation",
    "load_r2r",
    "navigable",
    "ndtw",
    "normalize_angle",
    "parse_r2r",
    "scans_of",
    "score_episode",
    "score_trajectories",
    "tsv_line",
    "view_elevation",
    "view_heading",
]
