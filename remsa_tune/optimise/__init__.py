"""Robust tuning of the compensation across the REmSA's load range (issue: optimise --robust)."""
