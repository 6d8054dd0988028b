"""Reports: the HTML inspection report and the Rerun review bridge."""
