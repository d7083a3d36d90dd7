"""Agreement with an independent renderer: glasspt scenes rebuilt and rendered in Mitsuba 3, and
the statistics that compare the two (optional extra: ``pip install -e '.[reference]'``)."""
