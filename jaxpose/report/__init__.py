"""A run's report: the paper's table for a fold, figures like the paper's, stage timings."""
