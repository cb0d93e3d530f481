"""Policies to record: `baku_arch`, a BAKU-architecture policy written from the paper. (BAKU's
own code, from its repository, is recorded through `attnscope_recorder.baku_repo`.)"""
