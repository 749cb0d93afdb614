"""The stingcal store: versioned calibrations and tares, runs, reductions and the audit log."""
