<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-6.824444" y="-109.499302" z="99.152202" active="1" name="chin"/>
 <point x="-33.610663" y="-56.235915" z="106.675535" active="1" name="mouth_left"/>
 <point x="18.980391" y="-54.271543" z="105.060784" active="1" name="mouth_right"/>
 <point x="-6.380200" y="-23.404042" z="131.578920" active="1" name="nose_tip"/>
 <point x="-51.287136" y="19.462152" z="84.150665" active="1" name="left_eye_left"/>
 <point x="-19.211519" y="17.228360" z="101.127692" active="1" name="left_eye_right"/>
 <point x="-4.404620" y="18.139426" z="110.318596" active="1" name="nose_bridge"/>
 <point x="9.055988" y="16.618602" z="100.271060" active="1" name="right_eye_left"/>
 <point x="38.282890" y="18.439526" z="83.287404" active="1" name="right_eye_right"/>
</PickedPoints>
