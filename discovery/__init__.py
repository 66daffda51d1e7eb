"""ssod's discovery layer: clustering, few-shot detection, the object map and its evaluation.

Imports ``mapping`` and ``perception`` only. Its stages arrive with the discovery issue.
"""
