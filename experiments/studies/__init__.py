"""Dated studies: each answered one question of an issue on the date its report names; rerun
one to redo that study, not as a routine check."""
