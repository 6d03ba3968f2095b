"""Signals: from IQ recordings (SigMF) to times of arrival with their own sigmas (`foxhunt toa`).

sigmf_io reads and writes the recordings, correlation holds the delay estimators (matched filter,
generalized cross-correlation, sub-sample peaks) and their Cramér-Rao sigmas, detection the
constant-false-alarm-rate detector, and toa turns a set of recordings into TOA rows.
"""
