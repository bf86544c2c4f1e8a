"""Episode datasets: format, expert generation, normalisation, action-chunk loader."""
