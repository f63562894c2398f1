"""Fault suite (issue 9): untrusted files, archives, interrupts, bad input."""
