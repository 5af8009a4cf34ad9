"""The reference view of each object: ``frames`` (a reference frame and its readers),
``rendered`` (a rendered CAD view), ``provider`` (the ``ReferenceProvider`` behind
``--references``), ``onboarding`` (the BOP-H3 onboarding picker)."""
