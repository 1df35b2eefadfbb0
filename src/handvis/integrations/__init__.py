"""Add-ons that put handvis's per-joint visibility into other hand trackers' results.

``handvis.integrations.mediapipe``: fills MediaPipe Hands' landmark ``visibility`` and
``presence`` fields (always 0 in MediaPipe itself).
"""
