"""Bundle block adjustment: problem, solver (LM + Schur), statistics."""
