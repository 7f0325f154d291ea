"""
Analyses of the learned hierarchy (paper Section 3 and appendix "Data Analysis"): recording
episodes, consistency in representing sub-goals (Table 1), PCA (Figure 3b), activity plots
(Figure 3a) and clamping (Figure 5). Command line: ``python -m sb3_remaster.analysis --help``;
documentation: ``docs/analysis.md``.
"""

from sb3_remaster.analysis.clamping import (
    average_segment_states,
    dwell_target,
    first_target_reached,
    make_scenes,
    run_clamp_experiment,
    segment_midpoints,
)
from sb3_remaster.analysis.consistency import (
    PAPER_TABLE1,
    normalise_time,
    normalised_profiles,
    normalised_time_knots,
    profile_consistency,
    recording_consistency,
)
from sb3_remaster.analysis.recording import EpisodeRecording, RecordEpisodesCallback, record_episodes

__all__ = [
    "PAPER_TABLE1",
    "EpisodeRecording",
    "RecordEpisodesCallback",
    "average_segment_states",
    "dwell_target",
    "first_target_reached",
    "make_scenes",
    "normalise_time",
    "normalised_profiles",
    "normalised_time_knots",
    "profile_consistency",
    "record_episodes",
    "recording_consistency",
    "run_clamp_experiment",
    "segment_midpoints",
]
