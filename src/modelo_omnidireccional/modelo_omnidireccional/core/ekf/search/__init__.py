"""The global search and the models it shares with the hypothesis bank:

    common.py      angle wrapping, the configurations' checks
    visibility.py  ScannerModel (what the sensor should see from a pose), Visibility (its fast
                   form for one map), AverageView (the posts in view from an average pose),
                   SensorExtent (the window the sensor really covers, learned from its
                   detections)
    scoring.py     ScoringConfig and the scan likelihood; the measurement model vectorised
    pairs.py       PairIndex: the map's post pairs sorted by distance
    search.py      GlobalSearch: the pose from one scan alone (its module doc: the method)
"""
from .pairs import PairIndex  # noqa: F401
from .scoring import (ScoringConfig, joint_innovation_log_det,  # noqa: F401
                      predict_measurements, scan_log_likelihood)
from .search import (EMPTY_RESULT, Candidate, GlobalSearch, SearchConfig,  # noqa: F401
                     SearchResult, same_pose)
from .visibility import AverageView, ScannerModel, SensorExtent, Visibility  # noqa: F401
