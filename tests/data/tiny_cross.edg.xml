<?xml version="1.0" encoding="UTF-8"?>
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="ce" from="c" to="e" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="ec" from="e" to="c" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="cn" from="c" to="n" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="nc" from="n" to="c" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="cw" from="c" to="w" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="wc" from="w" to="c" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="cs" from="c" to="s" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
    <edge id="sc" from="s" to="c" numLanes="1" speed="13.89" width="3.5" sidewalkWidth="2.0"/>
</edges>
