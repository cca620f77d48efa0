"""stereomamba.engine"""
