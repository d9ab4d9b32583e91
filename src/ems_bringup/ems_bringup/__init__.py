"""The ems command: configuration, in-process and graph runners, training, reports."""
