"""Lab workflow for the real Rolling Spider: ``spider-hil lab check`` (link and sensor
pre-flight check). The procedures around it are in ``docs/lab-guide.md``."""
