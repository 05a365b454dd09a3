//! Datasets: the paper's formats, day-as-task sampling, splits and a synthetic generator.
