"""The core of a reconstruction: the update rules, the recurrence and its scan, the sequence program, the run
specification, the output names and the argument checks."""
