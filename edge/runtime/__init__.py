"""edge/runtime"""
