"""Key expressions and message schemas shared by every service (filled in by the actor-learner work)."""
