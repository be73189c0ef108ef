"""Reading a source's health()/info() for the recorder and doctor never raises."""

from edge_agent.source_health import report
from edge_agent.types import SourceHealth


class Reports:
    def health(self):
        return SourceHealth(fps=30.0, n_frames=3, n_dropped=1, last_frame_age_s=0.1)

    def info(self):
        raise OSError("device gone")


def test_a_health_dataclass_becomes_a_dict():
    assert report(Reports(), "health") == {"fps": 30.0, "n_frames": 3, "n_dropped": 1,
                                           "last_frame_age_s": 0.1}


def test_a_failing_report_is_an_error_entry_not_an_exception():
    assert report(Reports(), "info") == {"error": "device gone"}


def test_a_source_without_the_method_reports_nothing():
    assert report(object(), "health") is None
