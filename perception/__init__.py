"""ssod's perception layer: class-agnostic proposals, cross-frame association, the embedding.

Imports ``mapping`` only (data flows ``mapping -> perception -> discovery``). Its stages arrive
with the perception issue.
"""
