"""The owner's stages over a run's model plan: protect (train the plan's models), method (the method's API
over a plan: co-train the key, calibrate it, verify plan models), demo (the whole job end to end) and study (several keys compared on the same models)."""
