"""Matching one pair: the pipeline of stages (pipeline.py) and what they call.

    pipeline.py     PairState, the stage list, Matcher, MatchResult
    model_choice.py the shipped model that fits a pair (nearest training spectra; a part: lowest loss), its frames
    network_map.py  feature maps, ZoomOut refinement with features and coordinates, deformation
    partial.py      a partial A: detection, rigid placement, the anchored map of its largest piece
    anchors.py      the anchored map: graph distances to anchors on a placed piece
    tta.py          test-time adaptation and its adaptive rule
    coverage.py     the region of B a partial A covers
    batch.py        pairs files, shards, worker processes

Conventions: p2p_ab (n_a,) gives for each vertex of A a vertex of B (what `fmatch match A B`
writes); C_ba (k, k) takes spectral coefficients on B to A (p2p_ab is read from it). Inside the
pipeline shapes are unit-area and centred and maps index cleaned vertices; results index the
user's original vertices. Every tuned value comes from settings.Settings.
"""
from .pipeline import Matcher, MatchResult

__all__ = ["Matcher", "MatchResult"]
