"""RFF core library: trajectory datasets with stable IDs, MuJoCo task suites, behaviour-data collection,
the Diffusion-QL agent, and (built on them) Relative Fisher Forgetting.

This package is the bottom layer: it never imports the web service, the database layer or the job queue.
"""

__version__ = "0.1.0"
