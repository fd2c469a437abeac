"""Real cameras: OpenCV capture and still images (`capture`), and the opener of camera specs (`open`)."""
