"""Monte Carlo runners: chunked, resumable, streamed to an on-disk store, run locally or on Ray."""
