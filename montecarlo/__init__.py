"""Monte-Carlo runs of the closed-loop dig over sampled soil conditions (`exdyn montecarlo`)."""
