"""Thin scripts that wire kdiff together and write results/ (see README)."""
