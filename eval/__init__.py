"""procam closed-loop evaluation."""
