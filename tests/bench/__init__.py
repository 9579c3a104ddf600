"""Tests of the benchmark baselines."""
